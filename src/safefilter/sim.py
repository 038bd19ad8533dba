"""Closed-loop simulation: nominal controller -> filter -> plant (Fig. 1)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .filters.base import FilterInfo
from .flow import rk_step
from .systems import ControlAffine

Array = jax.Array


class SimResult(NamedTuple):
    t: np.ndarray  # (N + 1,)
    x: np.ndarray  # (N + 1, n)
    u_des: np.ndarray  # (N, m)
    u: np.ndarray  # (N, m) applied input
    info: FilterInfo | None  # per step, stacked (None without a filter)

    def status_counts(self) -> dict[str, int]:
        """How often each filter status occurred."""
        from .filters.base import FilterStatus

        if self.info is None:
            return {}
        s = np.asarray(self.info.status).reshape(-1)
        return {st.name: int(np.sum(s == st)) for st in FilterStatus if np.any(s == st)}


def _plant_step(plant: ControlAffine, dt: float, substeps: int):
    h = dt / substeps

    @jax.jit
    def step(x, u):
        def body(x, _):
            return rk_step(lambda z: plant.dynamics(z, u), x, h, "rk4"), None

        return jax.lax.scan(body, x, None, length=substeps)[0]

    return step


def _nominal_fn(nominal, m: int, steps: int):
    if nominal is None:
        return lambda k, t, x: np.zeros(m)
    if callable(nominal):
        return lambda k, t, x: nominal(t, x)
    seq = np.asarray(nominal, dtype=np.float64).reshape(-1, m)
    if seq.shape[0] < steps:
        raise ValueError(f"nominal input sequence has {seq.shape[0]} steps, the simulation needs {steps}")
    return lambda k, t, x: seq[k]


def simulate(system: ControlAffine, controller, x0, duration: float, dt: float, *, nominal=None,
             plant: ControlAffine | None = None, substeps: int = 4, progress: bool = False) -> SimResult:
    """Simulate ``duration`` seconds with the filter called every ``dt`` (zero-order hold).

    ``controller``: a filter (``u, info = controller(x, u_des)``) or None for
    the unfiltered nominal input (clipped to U). ``nominal``: callable
    (t, x) -> u_des, an (N, m) input sequence, or None (zeros). ``plant``:
    the system integrated (default ``system``; pass a perturbed model for
    mismatch). The plant is integrated with RK4 at ``substeps`` steps per dt.
    """
    plant = system if plant is None else plant
    steps = int(round(duration / dt))
    if steps <= 0:
        raise ValueError(f"duration {duration} must be at least one step dt = {dt}")
    if int(substeps) < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    step = _plant_step(plant, dt, int(substeps))
    nom = _nominal_fn(nominal, system.m, steps)
    x = jnp.asarray(system.check_state(x0, "x0"))
    xs, uds, us, infos = [np.asarray(x)], [], [], []
    it = range(steps)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="simulate", unit="step")
    for k in it:
        t = k * dt
        u_des = np.asarray(nom(k, t, np.asarray(x)), dtype=np.float64).reshape(system.m)
        if controller is None:
            u = jnp.clip(u_des, system.u_min, system.u_max)
        else:
            u, info = controller(x, u_des)
            infos.append(info)
        x = step(x, u)
        xs.append(np.asarray(x))
        uds.append(u_des)
        us.append(np.asarray(u))
    info = jax.tree.map(lambda *a: np.stack([np.asarray(v) for v in a]), *infos) if infos else None
    return SimResult(np.arange(steps + 1) * dt, np.array(xs), np.array(uds), np.array(us), info)


def simulate_batch(system: ControlAffine, filt, x0s, u_des, dt: float, *, plant: ControlAffine | None = None,
                   substeps: int = 4) -> SimResult:
    """Many closed loops at once: vmap over initial states of the scanned simulation.

    ``u_des``: (B, N, m) nominal input sequences (one per initial state).
    Needs a filter with an in-JAX QP backend (``filt.step`` is not None).
    No validation inside: the batch is checked once up front.
    """
    if getattr(filt, "step", None) is None:
        raise ValueError("simulate_batch needs a filter with an in-JAX QP backend (qp='interval' or 'qpax')")
    plant = system if plant is None else plant
    x0s = np.asarray(x0s, dtype=np.float64)
    u_des = np.asarray(u_des, dtype=np.float64)
    if x0s.ndim != 2 or x0s.shape[1] != system.n:
        raise ValueError(f"x0s must have shape (B, {system.n}), got {x0s.shape}")
    if u_des.ndim != 3 or u_des.shape[0] != x0s.shape[0] or u_des.shape[2] != system.m:
        raise ValueError(f"u_des must have shape (B, N, {system.m}) with B = {x0s.shape[0]}, got {u_des.shape}")
    if not (np.all(np.isfinite(x0s)) and np.all(np.isfinite(u_des))):
        raise ValueError("x0s or u_des contain NaN/inf")
    h = dt / int(substeps)

    def one(x0, uds):
        def body(x, ud):
            u, info = filt.step(x, ud)

            def sub(z, _):
                return rk_step(lambda s: plant.dynamics(s, u), z, h, "rk4"), None

            xn = jax.lax.scan(sub, x, None, length=int(substeps))[0]
            return xn, (xn, u, info)

        _, (xs, us, infos) = jax.lax.scan(body, x0, uds)
        return jnp.concatenate([x0[None], xs]), us, infos

    xs, us, infos = jax.jit(jax.vmap(one))(jnp.asarray(x0s), jnp.asarray(u_des))
    steps = u_des.shape[1]
    return SimResult(np.arange(steps + 1) * dt, np.asarray(xs), u_des, np.asarray(us),
                     jax.tree.map(np.asarray, infos))
