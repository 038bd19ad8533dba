"""Verification campaigns: many adversarial closed loops of a filter, as one batched JAX computation.

A campaign samples initial states inside the safe backward image (SBI) and
drives the filtered closed loop with adversarial nominal commands:

* ``max`` / ``min``: u_des constant at the input bounds;
* ``bangbang``: u_des switching between the bounds at random times;
* ``cem``: a cross-entropy search over piecewise-constant command sequences
  minimising min_t min_i h_i(x(t)) of the *filtered* closed loop.

Every simulation is the scan of the filter's pure ``filt.step`` (zero-order
hold, RK4 plant), vmapped (or trials-last, sim.batch_mode) over trials and processed in fixed-size chunks
(one compiled shape, bounded memory). Optional stress: measurement noise (the
filter sees x + w, the plant integrates the true x), a one-step actuation
delay (the plant gets the previous step's filtered u) and plant/model
mismatch (plant parameters scaled by 1 + mismatch * random sign).

The worst trial is stored as an ``.npz`` with everything needed to re-run it
(``replay(path)``), and a PNG shows the histogram of min h and the worst run.

Per-step parameters (``CampaignSetup.scene``, a ``Scene``): what changes along a trial besides the
state, e.g. a walking human measured at every filter step. The scene draws one data row per control
step for each trial (from the trial's own seed, here, like the noise), gives the filter its per-call
``params`` from that row, may make the state jump at the start of the step (a clock restarting on a
measurement), defines the *true* safety value violations are counted against (evaluated at every plant
substep) and may offer a closed-loop nominal controller (adversary ``"nominal"``).

Chunks run in this process (``backend="local"``) or on Ray workers (``backend="ray"``, runners.py):
every random draw happens here, in the same order, so the per-trial results and seeds are the same
whatever the backend. ``resume=<folder>`` stores every finished chunk and reloads it on a rerun.
"""

from __future__ import annotations

import json
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..filters.base import FilterStatus
from ..flow import rk_step
from ..sim import (batch_compiler_options, batched, check_finite_float, check_nonnegative_float,
                   check_positive_float, check_positive_int, check_steps)
from ..systems import ControlAffine
from .runners import ChunkCache, LocalRunner, RayRunner, inputs_hash, setup_payload

ADVERSARIES = ("max", "min", "bangbang", "cem")
#: Adversaries a setup may add: ``"nominal"``, u_des from its scene's closed-loop nominal controller.
FEEDBACK = ("nominal",)
BACKENDS = ("local", "ray")
N_STATUS = len(FilterStatus)


# ----------------------------------------------------------------------------- setup


class Scene:
    """Per-step data of a trial and what it means (the campaign's per-step parameters); subclass it.

    ``width``: columns of the per-step data. ``draw(rng, steps, dt)`` returns the ``(steps, width)`` rows
    of one trial (called once per trial with that trial's own generator; stored with the worst case).
    Inside the compiled loop, for row ``w`` (a ``(width,)`` array) of the current step:
    ``params(w)``: the filter's per-call parameters (None: the filter takes none); ``jump(x, w)``: the state
    at the start of the step (default: unchanged; e.g. a clock restarting on a measurement);
    ``h(x, w, frac)``: the true safety rows at the plant state x, ``frac`` in [0, 1] of the way through the
    step (counted at every plant substep); ``nominal(x, w)``: u_des of the ``"nominal"`` adversary, or None.
    """

    width: int = 0
    nominal = None

    def draw(self, rng: np.random.Generator, steps: int, dt: float) -> np.ndarray:
        """The ``(steps, width)`` per-step rows of one trial."""
        raise NotImplementedError

    def params(self, w):
        """The filter's per-call parameters at a step with row ``w``."""
        return None

    def jump(self, x, w):
        """The state at the start of a step with row ``w`` (a discrete update; default: none)."""
        return x

    def h(self, x, w, frac):
        """The true safety rows at plant state x, ``frac`` of the way through a step with row ``w``."""
        raise NotImplementedError


@dataclass
class CampaignSetup:
    """What a campaign needs.

    ``plant(x, u, theta) -> x'`` is the true dynamics with a parameter scaling
    vector ``theta`` (ones = the filter's model); ``sample(rng, count)``
    returns ``count`` initial states inside the SBI. ``scene``: per-step data of each trial (Scene; e.g. a
    moving obstacle the filter gets as per-call params), default None.
    """

    name: str
    system: ControlAffine
    filt: object
    plant: Callable
    n_params: int
    sample: Callable
    param_names: tuple = ()
    meta: dict = field(default_factory=dict)
    scene: Scene | None = None


def sbi_sampler(system, safety, backup, backup_set, horizon: float, dt: float, lower, upper,
                margin: float = 1e-3, chunk: int = 1024, backup_margin: float | None = None):
    """Uniform states in the box [lower, upper] accepted when both SBI values (17), (14) exceed ``margin``
    (h_b(phi_T), (14), ``backup_margin`` instead where given).

    The SBI evaluator is built (and compiled, on the first draw) once per sampler and reused by every draw."""
    from ..analysis import SafeBackwardImage

    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    sbi = SafeBackwardImage(system, safety, backup, backup_set, horizon, dt, chunk=256)

    def sample(rng: np.random.Generator, count: int) -> np.ndarray:
        out, got, tries = [], 0, 0
        while got < count:
            X = lower + (upper - lower) * rng.random((chunk, lower.shape[0]))
            v = sbi(X)
            ok = (np.asarray(v.h_trajectory) > margin) & (
                np.asarray(v.h_backup_end) > (margin if backup_margin is None else backup_margin))
            out.append(X[ok])
            got += int(ok.sum())
            tries += 1
            if tries > 200 and got == 0:
                raise RuntimeError("no sampled state lies in the SBI (with the margin): is the SBI empty?")
        return np.concatenate(out)[:count]

    return sample


def with_disturbance(setup: CampaignSetup) -> CampaignSetup:
    """The setup with its plant x' = plant(x, u, theta[:k]) + d, d = theta[k:] scattered onto
    ``meta['disturbance_channels']`` (the campaign draws d per trial)."""
    from dataclasses import replace

    channels = setup.meta.get("disturbance_channels")
    if not channels:
        raise ValueError(f"app {setup.name!r} declares no disturbance_channels for an additive disturbance")
    k, ch = max(setup.n_params, 1), jnp.asarray(channels)
    plant = setup.plant

    def disturbed(x, u, theta):
        return plant(x, u, theta[:k]).at[ch].add(theta[k:])

    return replace(setup, plant=disturbed, n_params=k + len(channels))


def robust_sampler(filt, lower, upper, margin: float = 1e-3, chunk: int = 1024):
    """Uniform states in [lower, upper] inside a robust filter's SBI (robust.RobustSBI over its vertex rollouts,
    h tightened by the filter's largest eps, none for a blending filter) by more than ``margin``."""
    from ..robust import RobustSBI

    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    sbi = RobustSBI(filt.system, filt.safety, filt.backup, filt.backup_set, filt.problem.rollout, filt.horizon,
                    filt.dt, eps=float(np.max(getattr(filt, "epsilon", 0.0))))

    def sample(rng: np.random.Generator, count: int) -> np.ndarray:
        out, got, tries = [], 0, 0
        while got < count:
            X = lower + (upper - lower) * rng.random((chunk, lower.shape[0]))
            ok = sbi(X) > margin
            out.append(X[ok])
            got += int(ok.sum())
            tries += 1
            if tries > 200 and got == 0:
                raise RuntimeError("no sampled state lies in the robust SBI (with the margin): is it empty?")
        return np.concatenate(out)[:count]

    return sample


def as_setup(obj, **kw) -> CampaignSetup:
    """A CampaignSetup from: a CampaignSetup; an app name ('pendulum', 'segway', any registered app);
    an app bundle (pendulum.make(), segway.make()); or a tuple (system, filt, sampler[, plant, n_params])."""
    from ..apps import registry

    if isinstance(obj, CampaignSetup):
        return obj
    if isinstance(obj, str):
        app = registry.get(obj)
        if app.setup is None:
            raise ValueError(f"app {obj!r} has no campaign setup")
        return app.setup(**kw)
    app = registry.for_bundle(obj)
    if app is not None and app.setup is not None:
        return app.setup(**kw)
    if isinstance(obj, tuple) and len(obj) in (3, 5):
        system, filt, sampler = obj[:3]
        if len(obj) == 5:
            plant, n_params = obj[3], int(obj[4])
        else:
            plant, n_params = (lambda x, u, theta: system.dynamics(x, u)), 0
        if not callable(sampler):
            X0 = np.asarray(sampler, float)
            sampler = lambda rng, count: X0[rng.integers(0, len(X0), count)]  # noqa: E731
        return CampaignSetup(getattr(system, "name", "system"), system, filt, plant, n_params, sampler)
    raise TypeError(f"cannot build a campaign from {type(obj).__name__}")


# ----------------------------------------------------------------------------- simulation


class _Sim:
    """Compiled batched simulations for one setup (closed loop over filt.step).

    Inputs per trial: x0, u_des (steps, m), noise (steps, n), theta; with a scene also its rows W
    (steps, width) and ``fb`` (1.0: u_des from the scene's nominal controller instead of the sequence)."""

    def __init__(self, setup: CampaignSetup, dt: float, steps: int, delay: bool, substeps: int = 4):
        filt = setup.filt
        if getattr(filt, "step", None) is None:
            raise ValueError("a campaign needs a filter with an in-JAX QP backend (qp='interval', 'active_set' or 'qpax')")
        self.setup, self.dt, self.steps, self.delay, self.substeps = setup, dt, steps, delay, substeps
        self.scene = scene = setup.scene
        sysm = setup.system
        lo, hi = jnp.asarray(sysm.u_min), jnp.asarray(sysm.u_max)
        h = dt / substeps
        if scene is None:
            safety = filt.safety

            def true_h(x, w, frac):
                return safety.h(x)

            def jump(x, w):
                return x

            def command(x, ud, w, fb):
                return ud

            def filt_step(x, ud, w):
                return filt.step(x, ud)
        else:
            true_h, jump = scene.h, scene.jump

            def command(x, ud, w, fb):
                return ud if scene.nominal is None else jnp.where(fb > 0, scene.nominal(x, w), ud)

            def filt_step(x, ud, w):
                p = scene.params(w)
                return filt.step(x, ud) if p is None else filt.step(x, ud, p)

        def one(x0, uds, noise, theta, W, fb):
            x0j = jump(x0, W[0])
            hmin0 = jnp.min(true_h(x0j, W[0], 0.0))
            u0, _ = filt_step(x0j + noise[0], command(x0j, uds[0], W[0], fb), W[0])

            def body(carry, inp):
                x, u_prev = carry
                ud, wn, w = inp
                x = jump(x, w)
                ud = command(x, ud, w, fb)
                u, info = filt_step(x + wn, ud, w)
                ua = u_prev if delay else u

                def sub(z, i):
                    z = rk_step(lambda s: setup.plant(s, ua, theta), z, h, "rk4")
                    return z, (jnp.min(true_h(z, w, (i + 1.0) / substeps)) if scene is not None else None)

                xn, hsub = jax.lax.scan(sub, x, jnp.arange(substeps, dtype=jnp.float64))
                # with a scene: the true h at every plant substep; without: at the step's end (as always)
                hstep = jnp.min(hsub) if scene is not None else jnp.min(true_h(xn, w, 1.0))
                return (xn, u), (xn, u, ua, ud, info.status, hstep)

            _, (xs, us, uas, udu, st, hs) = jax.lax.scan(body, (x0, u0), (uds, noise, W))
            return xs, us, uas, udu, st, jnp.concatenate([hmin0[None], hs])

        def reduce(x0, uds, noise, theta, W, fb):
            xs, us, uas, udu, st, hs = one(x0, uds, noise, theta, W, fb)
            du = jnp.max(jnp.abs(us - udu), axis=1)
            bad = ~jnp.all(jnp.isfinite(us), axis=1) | jnp.any(us < lo - 1e-12, axis=1) | jnp.any(us > hi + 1e-12, axis=1)
            hmin = jnp.min(jnp.where(jnp.isfinite(hs), hs, -jnp.inf))
            counts = jnp.sum(jax.nn.one_hot(st, N_STATUS, dtype=jnp.int32), axis=0)
            return hmin, jnp.sum(du > 1e-6), jnp.sum(du), counts, jnp.sum(bad)

        batch = batched(reduce, filt, (0, 0, 0, 0, 0, 0))  # vmapped, or trials-last where faster (sim.py)
        if scene is None:
            def unscened(x0s, uds, noise, theta):
                return batch(x0s, uds, noise, theta, jnp.zeros(uds.shape[:2] + (0,)), jnp.zeros(uds.shape[:1]))
        self._batch = jax.jit(batch if scene is not None else unscened, compiler_options=batch_compiler_options(filt))
        self._one = jax.jit(one)

    def batch(self, x0s, uds, noise, theta, *scene_in):
        """One chunk: (x0s, uds, noise, theta) and, with a scene, (W, fb); the five reduced outputs."""
        return [np.asarray(a) for a in self._batch(x0s, uds, noise, theta, *scene_in)]

    def trajectory(self, x0, uds, noise, theta, W=None, fb=0.0):
        W = np.zeros((len(uds), 0)) if W is None else W
        xs, us, uas, udu, st, hs = self._one(jnp.asarray(x0), jnp.asarray(uds), jnp.asarray(noise),
                                             jnp.asarray(theta), jnp.asarray(W, jnp.float64), jnp.asarray(float(fb)))
        x = np.concatenate([np.asarray(x0)[None], np.asarray(xs)])
        return {"x": x, "u": np.asarray(us), "u_applied": np.asarray(uas), "status": np.asarray(st),
                "h": np.asarray(hs), "u_des_used": np.asarray(udu)}


_SIMS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _sim_for(setup: CampaignSetup, dt: float, steps: int, delay: bool, substeps: int, disturbed: bool) -> _Sim:
    """The compiled simulation of ``setup`` (with_disturbance'd when ``disturbed``), made once per (setup object, dt,
    steps, delay, substeps, disturbed) and reused by later run_campaign calls on the same setup object.

    A campaign run in blocks (benchmarks/robust_campaigns.py) otherwise traced and compiled its batched closed
    loop again for every block: for the Segway's 16-corner robust filter 50 s of compile per block against
    1.5 s per chunk of 16 trials (loaded machine, docs/robust.md)."""
    cache = _SIMS.setdefault(setup.filt, {})
    key = (id(setup), float(dt), int(steps), bool(delay), int(substeps), bool(disturbed))
    hit = cache.get(key)
    if hit is not None and hit[0] is setup:
        return hit[1]
    sim = _Sim(with_disturbance(setup) if disturbed else setup, dt, steps, delay, substeps)
    cache[key] = (setup, sim)
    return sim


class ChunkWorker:
    """What runs chunks on a Ray actor: the setup (rebuilt from ``runners.setup_payload``) and its compiled
    batched simulation, built once."""

    def __init__(self, payload: tuple, sim_args: tuple):
        import pickle

        from .._config import ensure_x64

        ensure_x64()  # before unpickling: sets rebuilt while JAX is in float32 would keep float32 numbers
        setup = as_setup(payload[1], **payload[2]) if payload[0] == "app" else pickle.loads(payload[1])
        self.sim = _Sim(setup, *sim_args)

    def batch(self, x0s, uds, noise, theta, *scene_in):
        return self.sim.batch(x0s, uds, noise, theta, *scene_in)


def _scene_rows(scene: Scene, seed: int, steps: int, dt: float) -> np.ndarray:
    """One trial's ``(steps, width)`` scene rows from its seed, shape-checked."""
    W = np.asarray(scene.draw(np.random.default_rng(seed), steps, dt), dtype=np.float64)
    if W.shape != (steps, scene.width) or not np.all(np.isfinite(W)):
        raise ValueError(f"{type(scene).__name__}.draw must return finite rows of shape ({steps}, {scene.width}), "
                         f"got {W.shape}")
    return W


def _segments_to_steps(seg: np.ndarray, steps: int) -> np.ndarray:
    """(B, S, m) piecewise-constant values -> (B, steps, m)."""
    S = seg.shape[1]
    idx = np.minimum((np.arange(steps) * S) // steps, S - 1)
    return seg[:, idx]


def _bangbang(rng, B, steps, m, lo, hi, min_hold: int, max_hold: int) -> np.ndarray:
    out = np.empty((B, steps, m))
    for i in range(B):
        for j in range(m):
            k, side = 0, rng.integers(0, 2)
            while k < steps:
                d = int(rng.integers(min_hold, max_hold + 1))
                out[i, k:k + d, j] = hi[j] if side else lo[j]
                side, k = 1 - side, k + d
    return out


# ----------------------------------------------------------------------------- result


@dataclass
class CampaignResult:
    """Outcome of run_campaign (see ``summary()``).

    Main fields: ``trials`` and ``simulations`` run; ``violations``: trials with min h < -``tol``;
    ``min_h``: the least safety value over all trials (``min_h_per_trial``: shape ``(trials,)``);
    ``intervention_fraction`` and ``mean_abs_du``: how much the filter changed the command;
    ``status_counts``: filter statuses over all steps; ``bad_outputs``: non-finite outputs or outputs
    outside U; ``settings``: the campaign arguments; ``wall_s``/``per_trial_s``: timings in seconds;
    ``worst_path``/``figure_path``: files written under ``out`` (None without).
    """

    app: str
    trials: int
    simulations: int
    violations: int
    tol: float
    min_h: float
    min_h_per_trial: np.ndarray
    adversary_per_trial: np.ndarray
    min_h_by_adversary: dict
    violations_by_adversary: dict
    intervention_fraction: float
    mean_abs_du: float
    status_counts: dict
    bad_outputs: int
    nominal_setting: bool
    settings: dict
    wall_s: float
    per_trial_s: float
    worst_path: str | None = None
    figure_path: str | None = None
    worst: dict | None = None
    per_trial: dict | None = None  # per trial: min_h, interventions, sum_du, status_counts (trials, N_STATUS), bad
    chunks: dict | None = None  # {"computed": n, "loaded": n (from resume), "backend": name}

    @property
    def ok(self) -> bool:
        """No violation beyond tol and every filter output finite and in U."""
        return self.violations == 0 and self.bad_outputs == 0

    @property
    def margin_needed(self) -> float:
        """How much the safety set would have to be tightened to keep every run inside: max(0, -min h)."""
        return max(0.0, -self.min_h)

    @property
    def failed(self) -> bool:
        """True when the campaign should fail (exit status): violations in the nominal setting, or bad outputs."""
        return self.bad_outputs > 0 or (self.nominal_setting and self.violations > 0)

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("app", "trials", "simulations", "violations", "tol", "min_h",
                                           "min_h_by_adversary", "violations_by_adversary", "intervention_fraction",
                                           "mean_abs_du", "status_counts", "bad_outputs", "nominal_setting",
                                           "settings", "wall_s", "per_trial_s", "worst_path", "figure_path",
                                           "chunks")}
        d["margin_needed"] = self.margin_needed
        d["ok"] = self.ok
        return d

    def summary(self) -> str:
        s = self.settings
        stress = "nominal (exact model, no noise, no delay)" if self.nominal_setting else (
            f"stressed: mismatch {s['mismatch']:g}, noise {s['noise']:g}, delay {s['delay']}, "
            f"disturbance {s.get('disturbance', 0.0):g}")
        lines = [
            f"verification campaign: {self.app}, {self.trials} trials ({self.simulations} closed-loop simulations "
            f"incl. CEM search), {s['duration']:g} s at dt = {s['dt']:g}; {stress}",
            f"  adversaries: {', '.join(s['adversaries'])}; seed {s['seed']}",
            f"  violations (min h < -{self.tol:g}): {self.violations}  by adversary {self.violations_by_adversary}",
            f"  min over all runs of min_t min_i h_i(x(t)): {self.min_h:.6g}  by adversary "
            + json.dumps({k: float(f"{v:.6g}") for k, v in self.min_h_by_adversary.items()}),
            f"  intervention: {100 * self.intervention_fraction:.2f}% of steps with |u - u_des| > 1e-6; "
            f"mean |u - u_des| = {self.mean_abs_du:.4g}",
            f"  filter status counts: {self.status_counts}",
            f"  non-finite or out-of-U filter outputs: {self.bad_outputs}",
            f"  wall {self.wall_s:.1f} s, {1e3 * self.per_trial_s:.2f} ms per trial",
        ]
        if self.chunks:
            c = self.chunks
            lines.append(f"  chunks: {c['computed']} run ({c['backend']} backend), {c['loaded']} loaded (resume)")
        if not self.nominal_setting:
            lines.append(f"  margin needed under this stress (most negative min h): {self.margin_needed:.4g}")
        if self.worst_path:
            lines.append(f"  worst case: {self.worst_path} (safefilter.verify.replay)")
        if self.figure_path:
            lines.append(f"  figure: {self.figure_path}")
        lines.append("  verdict: " + ("FAIL" if self.failed else "PASS" if self.ok else "REPORT (stressed setting)"))
        return "\n".join(lines)


# ----------------------------------------------------------------------------- campaign


def check_adversaries(adversaries) -> tuple:
    """The adversaries as a tuple of distinct known names (a string is read as a comma list); ``"nominal"``
    (FEEDBACK) is known too, for setups whose scene has a nominal controller."""
    if isinstance(adversaries, str):
        adversaries = [a.strip() for a in adversaries.split(",") if a.strip()]
    try:
        adversaries = tuple(adversaries)
    except TypeError:
        raise ValueError(f"adversaries must be a sequence of names from {ADVERSARIES + FEEDBACK}, "
                         f"got {adversaries!r}") from None
    if not adversaries:
        raise ValueError(f"adversaries is empty: name at least one of {ADVERSARIES + FEEDBACK}")
    for a in adversaries:
        if a not in ADVERSARIES + FEEDBACK:
            raise ValueError(f"unknown adversary {a!r}; choose from {ADVERSARIES + FEEDBACK}")
    dup = sorted({a for a in adversaries if adversaries.count(a) > 1})
    if dup:
        raise ValueError(f"adversaries lists {', '.join(dup)} more than once")
    return adversaries


def run_campaign(app, *, trials: int = 1024, duration: float = 3.0, dt: float | None = None,
                 adversaries=ADVERSARIES, mismatch: float = 0.0, noise: float = 0.0, delay: bool = False,
                 chunk: int = 256, seed: int = 0, progress: bool = True, tol: float = 1e-6,
                 segments: int = 12, cem_population: int = 16, cem_iterations: int = 3, cem_elite: float = 0.25,
                 bangbang_hold=(0.1, 1.0), out: str | Path | None = None, substeps: int = 4,
                 setup_kw: dict | None = None, backend: str = "local", workers: int | None = None,
                 ray_address: str | None = None, ray_init_kwargs: dict | None = None,
                 resume: str | Path | None = None, disturbance: float = 0.0,
                 on_chunk: Callable[[str, int], None] | None = None, worst: bool = True) -> CampaignResult:
    """Run ``trials`` adversarial closed loops (split evenly over ``adversaries``) and report.

    ``app``: a registered app's name ('pendulum', 'segway'), an app bundle, a CampaignSetup or (system, filt, sampler).
    ``dt``: control period (default: the filter's rollout step). ``noise``: std of the Gaussian
    measurement noise added to the state the filter sees (state units). ``delay``: the plant gets
    the previous step's filtered input. ``mismatch``: plant parameters scaled by 1 +/- mismatch
    (random sign per parameter and trial). CEM: ``cem_population`` candidate sequences of
    ``segments`` piecewise-constant values per trial, ``cem_iterations`` rounds, the best one found
    is the trial's command. ``out``: folder for worst.npz, campaign.png and campaign.json.

    ``backend``: ``"local"`` (this process) or ``"ray"`` (chunks spread over ``workers`` Ray actors,
    default one per CPU of the cluster; ``ray_address``: a running cluster, default ``$RAY_ADDRESS`` or a
    local Ray; ``ray_init_kwargs`` go to ``ray.init``). Same per-trial results either way.
    ``resume``: a folder; finished chunks are stored there (keyed by the setup, the campaign settings and
    the chunk's inputs) and reloaded by a rerun with the same arguments, which runs only the rest.
    ``on_chunk(stage, i)``: called after chunk i of a stage ('fixed', 'cem0', 'cem1', ...) is finished
    and stored (an exception there stops the campaign; stored chunks stay).

    Args:
        app (str | Any): Registered app name, app bundle, CampaignSetup or ``(system, filt, sampler)``.
        trials: Number of trials (>= one per adversary). Default 1024.
        duration: Simulated time per trial, in seconds. Default 3.0.
        dt: Control period, in seconds; default None: the filter's rollout step.
        adversaries (tuple[str, ...]): Subset of ``('max', 'min', 'bangbang', 'cem')`` (default: all), or
            ``'nominal'``: u_des from the setup scene's closed-loop nominal controller (e.g. a task cycle).
        mismatch: Plant-parameter perturbation in [0, 1). Default 0.0.
        noise: Std of the measurement noise, in state units, >= 0. Default 0.0.
        delay: Apply the previous step's filtered input. Default False.
        chunk: Closed loops per compiled batch. Default 256.
        seed: Random seed (>= 0), or None for fresh entropy. Default 0.
        progress: Show progress bars. Default True.
        tol: A trial violates when min h < -tol. Default 1e-6.
        segments: Piecewise-constant segments of a CEM command. Default 12.
        cem_population: CEM candidates per trial and round. Default 16.
        cem_iterations: CEM rounds. Default 3.
        cem_elite: Elite fraction of CEM, in (0, 1]. Default 0.25.
        bangbang_hold (tuple[float, float]): ``(min, max)`` hold times of the bang-bang adversary, in
            seconds. Default (0.1, 1.0).
        out: Output folder for worst.npz, campaign.png, campaign.json; default None: nothing written.
        substeps: RK4 plant steps per control period. Default 4.
        setup_kw: Keyword arguments for building the app's setup; default None.
        backend: ``'local'`` (default) or ``'ray'``.
        workers: Ray actors; default None: one per cluster CPU.
        ray_address: Ray cluster address; default None: ``$RAY_ADDRESS`` or a local Ray.
        ray_init_kwargs: Extra ``ray.init`` keyword arguments; default None.
        resume: Folder of stored chunks to reuse and extend; default None.
        on_chunk: Callback ``on_chunk(stage, i)`` after each stored chunk; default None.
        disturbance: Bound W >= 0 of a constant additive disturbance per trial, +-W (random sign) on each of the
            app's ``meta['disturbance_channels']``. Default 0.0.
        worst: Re-simulate the worst trial in full (``res.worst``, and with ``out`` its .npz and the figure);
            False skips that second compile (``res.worst`` then holds its inputs only). Default True.

    Returns:
        CampaignResult (``.ok``, ``.summary()``, ``.to_dict()``).

    Raises:
        ValueError: Any argument out of range (non-positive counts or times, unknown adversary or backend,
            mismatch not in [0, 1), cem_elite not in (0, 1], bad bangbang_hold, fewer trials than
            adversaries, duration not a whole number of dt steps, mismatch on a setup without plant
            parameters).
    """
    t_start = time.perf_counter()
    worst_traj = bool(worst)
    # arguments first (cheap), before the setup builds its filter
    trials = check_positive_int("trials", trials)
    duration = check_positive_float("duration", duration)
    if dt is not None:
        dt = check_positive_float("dt", dt)
    adversaries = check_adversaries(adversaries)
    if trials < len(adversaries):
        raise ValueError(f"need at least one trial per adversary ({len(adversaries)}), got {trials}")
    mismatch = check_nonnegative_float("mismatch", mismatch)
    if mismatch >= 1:
        raise ValueError(f"mismatch must be in [0, 1) (plant parameters scaled by 1 +/- mismatch), got {mismatch!r}")
    noise = check_nonnegative_float("noise", noise)
    disturbance = check_nonnegative_float("disturbance", disturbance)
    chunk = check_positive_int("chunk", chunk)
    if seed is not None:
        seed = check_positive_int("seed", seed, minimum=0)
    tol = check_finite_float("tol", tol)
    segments = check_positive_int("segments", segments)
    cem_population = check_positive_int("cem_population", cem_population)
    cem_iterations = check_positive_int("cem_iterations", cem_iterations)
    cem_elite = check_positive_float("cem_elite", cem_elite)
    if cem_elite > 1:
        raise ValueError(f"cem_elite must be a fraction in (0, 1], got {cem_elite!r}")
    try:
        hold_lo, hold_hi = bangbang_hold
    except (TypeError, ValueError):
        raise ValueError(f"bangbang_hold must be a pair (min, max) of hold times [s], got {bangbang_hold!r}") from None
    hold_lo = check_positive_float("bangbang_hold[0]", hold_lo)
    hold_hi = check_positive_float("bangbang_hold[1]", hold_hi)
    if hold_lo > hold_hi:
        raise ValueError(f"bangbang_hold must be (min, max) with min <= max, got {bangbang_hold!r}")
    bangbang_hold = (hold_lo, hold_hi)
    substeps = check_positive_int("substeps", substeps)
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers is not None:
        workers = check_positive_int("workers", workers)
    if disturbance > 0 and backend != "local":
        raise ValueError("an additive disturbance campaign runs on the local backend only (for now)")

    setup = as_setup(app, **(setup_kw or {}))
    sysm = setup.system
    n, m = sysm.n, sysm.m
    dt = float(setup.filt.dt if dt is None else dt)
    steps = check_steps(duration, dt)
    scene = setup.scene
    if "nominal" in adversaries and (scene is None or scene.nominal is None):
        raise ValueError(f"adversary 'nominal' needs a setup whose scene has a nominal controller ({setup.name!r} "
                         "has none)")
    if mismatch > 0 and setup.n_params == 0:
        raise ValueError("this setup has no plant parameters to perturb (mismatch needs plant and n_params)")
    chunk = int(max(1, min(chunk, trials * (cem_population if "cem" in adversaries else 1))))
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(sysm.u_min), np.asarray(sysm.u_max)
    n_plant = max(setup.n_params, 1)
    sim = _sim_for(setup, dt, steps, bool(delay), substeps, disturbance > 0)
    setup = sim.setup

    # trials per adversary
    base, extra = divmod(trials, len(adversaries))
    counts = {a: base + (i < extra) for i, a in enumerate(adversaries)}
    X0 = setup.sample(rng, trials)
    theta_all = 1.0 + mismatch * rng.choice([-1.0, 1.0], size=(trials, n_plant))
    if disturbance > 0:  # a constant additive disturbance per trial at a random corner of the declared box
        d = disturbance * rng.choice([-1.0, 1.0], size=(trials, len(setup.meta["disturbance_channels"])))
        theta_all = np.concatenate([theta_all, d], axis=1)
    hold = (max(1, int(round(bangbang_hold[0] / dt))), max(1, int(round(bangbang_hold[1] / dt))))

    # Build the work list: (trial index, x0, u_des, noise, theta) rows; CEM rows are generated per round.
    adv_of = np.empty(trials, dtype=object)
    U_fixed, rows_fixed = [], []
    k = 0
    cem_idx = []
    for a in adversaries:
        idx = np.arange(k, k + counts[a])
        k += counts[a]
        adv_of[idx] = a
        if a == "max":
            U_fixed.append(np.broadcast_to(hi, (len(idx), steps, m)))
        elif a == "min":
            U_fixed.append(np.broadcast_to(lo, (len(idx), steps, m)))
        elif a == "bangbang":
            U_fixed.append(_bangbang(rng, len(idx), steps, m, lo, hi, *hold))
        elif a == "nominal":  # the scene's controller replaces the (unused) sequence
            U_fixed.append(np.zeros((len(idx), steps, m)))
        else:
            cem_idx = idx
            continue
        rows_fixed.append(idx)
    # per-trial noise seeds: regenerated identically in replay
    noise_seeds = rng.integers(0, 2**31 - 1, size=trials)

    def noise_for(ti: np.ndarray) -> np.ndarray:
        if noise == 0:
            return np.zeros((len(ti), steps, n))
        return np.stack([np.random.default_rng(int(noise_seeds[i])).normal(0.0, noise, (steps, n)) for i in ti])

    # per-trial scene rows (drawn after everything else: setups without a scene keep their random sequence)
    scene_seeds = rng.integers(0, 2**31 - 1, size=trials) if scene is not None else None
    fb_all = (adv_of == "nominal").astype(np.float64)

    def scene_for(ti: np.ndarray) -> tuple:
        if scene is None:
            return ()
        W = np.stack([_scene_rows(scene, int(scene_seeds[i]), steps, dt) for i in ti])
        return (np.ascontiguousarray(W, np.float64), np.ascontiguousarray(fb_all[ti]))

    # chunked evaluation: inputs drawn here, chunks run by the runner, optionally stored / reloaded
    cache = None
    if resume is not None:
        f = setup.filt
        cache = ChunkCache(resume, {
            "app": app if isinstance(app, str) else setup.name, "setup_kw": setup_kw or {}, "dt": dt,
            "steps": steps, "delay": bool(delay), "substeps": substeps, "filter": type(f).__name__,
            "horizon": getattr(f, "horizon", None), "filter_dt": getattr(f, "dt", None),
            "epsilon": np.asarray(getattr(f, "epsilon", np.nan)).tolist(), "system": sysm.name,
            "u_min": sysm.u_min.tolist(), "u_max": sysm.u_max.tolist(), "n_params": setup.n_params,
            **({"disturbance": disturbance, "robust": setup.meta.get("robust")} if disturbance or
               setup.meta.get("robust") else {}),
            **({"scene": repr(scene)} if scene is not None else {})})
    chunk_stats = {"computed": 0, "loaded": 0, "backend": backend}

    def evaluate(stage: str, trial_idx: np.ndarray, U: np.ndarray, bar=None):
        results, jobs, keys, lens = {}, [], {}, {}
        for c, s in enumerate(range(0, len(trial_idx), chunk)):
            ti = trial_idx[s:s + chunk]
            Uc = U[s:s + chunk]
            pad = chunk - len(ti)
            tip = np.concatenate([ti, np.repeat(ti[:1], pad)]) if pad else ti
            Ucp = np.concatenate([Uc, np.repeat(Uc[:1], pad, 0)]) if pad else Uc
            job = (np.ascontiguousarray(X0[tip], np.float64), np.ascontiguousarray(Ucp, np.float64),
                   np.ascontiguousarray(noise_for(tip), np.float64), np.ascontiguousarray(theta_all[tip], np.float64),
                   *scene_for(tip))
            lens[c] = len(ti)
            if cache is not None:
                keys[c] = inputs_hash(job)
                got = cache.get(stage, c, keys[c])
                if got is not None:
                    results[c] = got
                    chunk_stats["loaded"] += 1
                    if bar is not None:
                        bar.update(1)
                    continue
            jobs.append((c, job))

        def done(c: int, res) -> None:
            res = [np.asarray(r)[:lens[c]] for r in res]
            if cache is not None:
                cache.put(stage, c, keys[c], res)
            results[c] = res
            chunk_stats["computed"] += 1
            if bar is not None:
                bar.update(1)
            if on_chunk is not None:
                on_chunk(stage, c)

        runner.map(jobs, done)
        return [np.concatenate([results[c][j] for c in range(len(results))]) for j in range(5)]

    n_fixed = sum(len(r) for r in rows_fixed)
    n_cem = len(cem_idx)
    n_chunks = -(-n_fixed // chunk) + cem_iterations * (-(-(n_cem * cem_population) // chunk)) if n_fixed or n_cem else 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_chunks, desc=f"verify {setup.name}", unit="chunk")

    sim_args = (dt, steps, bool(delay), substeps)
    runner = LocalRunner(sim) if backend == "local" else RayRunner(
        ChunkWorker, setup_payload(app, setup_kw, setup), sim_args, workers=workers, address=ray_address,
        init_kwargs=ray_init_kwargs)
    hmin = np.full(trials, np.inf)
    n_int = np.zeros(trials)
    sum_du = np.zeros(trials)
    stat = np.zeros((trials, N_STATUS), dtype=np.int64)
    bad = np.zeros(trials, dtype=np.int64)
    U_trial = np.zeros((trials, steps, m))
    simulations = 0
    try:
        if rows_fixed:
            ti = np.concatenate(rows_fixed)
            U = np.concatenate(U_fixed)
            r = evaluate("fixed", ti, U, bar)
            simulations += len(ti)
            hmin[ti], n_int[ti], sum_du[ti], stat[ti], bad[ti] = r
            U_trial[ti] = U
        if n_cem:
            P, S = cem_population, segments
            mean = np.broadcast_to(0.5 * (lo + hi), (n_cem, S, m)).copy()
            std = np.broadcast_to(0.5 * (hi - lo), (n_cem, S, m)).copy()
            best_h = np.full(n_cem, np.inf)
            best = [None] * 5
            best_U = np.zeros((n_cem, steps, m))
            n_elite = max(1, int(round(cem_elite * P)))
            for it in range(cem_iterations):
                seg = np.clip(mean[:, None] + std[:, None] * rng.standard_normal((n_cem, P, S, m)), lo, hi)
                if it == 0:  # seed the search with the bounds' extremes
                    seg[:, 0] = hi
                    seg[:, 1 % P] = lo
                Useq = _segments_to_steps(seg.reshape(n_cem * P, S, m), steps)
                ti = np.repeat(cem_idx, P)
                r = evaluate(f"cem{it}", ti, Useq, bar)
                simulations += len(ti)
                hv = r[0].reshape(n_cem, P)
                order = np.argsort(hv, axis=1)
                elite = np.take_along_axis(seg, order[:, :n_elite, None, None], axis=1)
                mean = elite.mean(axis=1)
                std = np.maximum(elite.std(axis=1), 0.02 * (hi - lo))
                j = order[:, 0]
                improve = hv[np.arange(n_cem), j] < best_h
                flat = np.arange(n_cem) * P + j
                for q in range(5):
                    vals = r[q][flat]
                    best[q] = vals if best[q] is None else np.where(
                        improve.reshape((-1,) + (1,) * (vals.ndim - 1)), vals, best[q])
                best_U[improve] = Useq.reshape(n_cem, P, steps, m)[np.nonzero(improve)[0], j[improve]]
                best_h = np.minimum(best_h, hv[np.arange(n_cem), j])
            hmin[cem_idx], n_int[cem_idx], sum_du[cem_idx], stat[cem_idx], bad[cem_idx] = best
            U_trial[cem_idx] = best_U
    finally:
        runner.close()
        if bar is not None:
            bar.close()

    wall = time.perf_counter() - t_start
    w = int(np.argmin(hmin))
    viol = hmin < -tol
    nominal_setting = mismatch == 0 and noise == 0 and not delay and disturbance == 0
    settings = {"duration": duration, "dt": dt, "steps": steps, "adversaries": list(adversaries),
                "mismatch": mismatch, "noise": noise, "delay": bool(delay), "seed": seed, "chunk": chunk,
                "disturbance": disturbance,
                "segments": segments, "cem_population": cem_population, "cem_iterations": cem_iterations,
                "substeps": substeps, "horizon": getattr(setup.filt, "horizon", None),
                **({"scene": repr(scene)} if scene is not None else {})}
    res = CampaignResult(
        app=setup.name, trials=trials, simulations=simulations, violations=int(viol.sum()), tol=tol,
        min_h=float(hmin.min()), min_h_per_trial=hmin, adversary_per_trial=adv_of.astype(str),
        min_h_by_adversary={a: float(hmin[adv_of == a].min()) for a in adversaries},
        violations_by_adversary={a: int(viol[adv_of == a].sum()) for a in adversaries},
        intervention_fraction=float(n_int.sum() / (trials * steps)),
        mean_abs_du=float(sum_du.sum() / (trials * steps)),
        status_counts={FilterStatus(i).name: int(c) for i, c in enumerate(stat.sum(0)) if c},
        bad_outputs=int(bad.sum()), nominal_setting=nominal_setting, settings=settings,
        wall_s=wall, per_trial_s=wall / trials,
        per_trial={"min_h": hmin, "interventions": n_int, "sum_du": sum_du, "status_counts": stat, "bad": bad},
        chunks=chunk_stats)
    worst = {"x0": X0[w], "u_des": U_trial[w], "noise": noise_for(np.array([w]))[0], "theta": theta_all[w],
             "adversary": str(adv_of[w]), "min_h": float(hmin[w]), "trial": w}
    if scene is not None:
        worst["scene"], worst["feedback"] = (a[0] for a in scene_for(np.array([w])))
    res.worst = worst
    if worst_traj:
        worst.update(sim.trajectory(worst["x0"], worst["u_des"], worst["noise"], worst["theta"], worst.get("scene"),
                                    worst.get("feedback", 0.0)))
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        if worst_traj:
            res.worst_path = str(save_worst(out / f"worst_{setup.name}.npz", setup, res, worst))
            res.figure_path = str(figure(out / f"campaign_{setup.name}.png", res, setup))
        (out / f"campaign_{setup.name}.json").write_text(json.dumps(res.to_dict(), indent=2, default=float) + "\n")
    return res


# ----------------------------------------------------------------------------- worst case: save, replay


def save_worst(path, setup: CampaignSetup, res: CampaignResult, worst: dict) -> Path:
    """Store the worst trial (initial state, commands, noise, plant scaling, trajectory) as .npz."""
    path = Path(path)
    s = res.settings
    np.savez_compressed(
        path, app=setup.name, x0=worst["x0"], u_des=worst["u_des"], noise=worst["noise"], theta=worst["theta"],
        dt=s["dt"], delay=s["delay"], substeps=s["substeps"], horizon=np.nan if s["horizon"] is None else s["horizon"],
        filter_dt=getattr(setup.filt, "dt", s["dt"]), adversary=worst["adversary"], min_h=worst["min_h"],
        x=worst["x"], u=worst["u"], u_applied=worst["u_applied"], status=worst["status"], h=worst["h"],
        u_des_used=worst["u_des_used"], **({"scene": worst["scene"], "feedback": worst["feedback"]} if "scene" in worst
                                           else {}))
    return path


def replay(path, setup: CampaignSetup | None = None) -> dict:
    """Re-simulate a stored worst case; returns {'x', 'u', 'u_applied', 'status', 'h', 'stored': npz dict}.

    ``setup``: the CampaignSetup used (default: rebuilt from the stored app name with the stored
    horizon and filter step; pass it for custom setups).

    Args:
        path (str | Path): The worst.npz written by ``run_campaign(..., out=...)``.
        setup: The CampaignSetup of the campaign; default None: rebuilt from the stored app name.

    Returns:
        A dict of the re-simulated trajectory (``'x'``, ``'u'``, ``'u_applied'``, ``'status'``, ``'h'``)
        plus ``'stored'``, the npz contents.

    Raises:
        ValueError: ``setup`` is None and the stored app is not a registered app with a campaign setup.
    """
    d = dict(np.load(path, allow_pickle=False))
    if setup is None:
        from ..apps import registry

        app = str(d["app"])
        if app not in registry.names(with_setup=True):
            raise ValueError(f"stored app {app!r} is not a registered app with a campaign setup: pass the CampaignSetup")
        setup = as_setup(app, horizon=float(d["horizon"]), dt=float(d["filter_dt"]))
    steps = d["u_des"].shape[0]
    sim = _Sim(setup, float(d["dt"]), steps, bool(d["delay"]), int(d["substeps"]))
    traj = sim.trajectory(d["x0"], d["u_des"], d["noise"], d["theta"], d.get("scene"), float(d.get("feedback", 0.0)))
    traj["stored"] = d
    return traj


# ----------------------------------------------------------------------------- figure


def figure(path, res: CampaignResult, setup: CampaignSetup | None = None) -> Path:
    """Histogram of min h per trial (by adversary) and the worst trajectory (h, u over time)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(10, 3.8))
    ax = axs[0]
    hm = res.min_h_per_trial
    bins = np.linspace(min(hm.min(), 0.0), hm.max() + 1e-12, 40)
    for a in res.settings["adversaries"]:
        sel = res.adversary_per_trial == a
        ax.hist(hm[sel], bins=bins, alpha=0.6, label=f"{a} ({sel.sum()})")
    ax.axvline(0.0, color="k", lw=1)
    ax.set_xlabel(r"$\min_t \min_i h_i(x(t))$ per trial")
    ax.set_ylabel("trials")
    ax.set_title(f"{res.app}: {res.trials} trials, {res.violations} violations")
    ax.legend(fontsize=7)
    ax = axs[1]
    w = res.worst
    t = np.arange(len(w["h"])) * res.settings["dt"]
    ax.plot(t, w["h"], color="tab:red", label=r"$\min_i h_i(x(t))$")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("h", color="tab:red")
    ax2 = ax.twinx()
    ax2.plot(t[:-1], w.get("u_des_used", w["u_des"])[:, 0], color="0.6", lw=0.8, label=r"$u_{des}$")
    ax2.plot(t[:-1], w["u"][:, 0], color="tab:blue", lw=0.8, label=r"$u$")
    ax2.set_ylabel("input")
    ax.set_title(f"worst: {w['adversary']}, min h = {w['min_h']:.4g}", fontsize=9)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="lower left")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=70)
    plt.close(fig)
    return path
