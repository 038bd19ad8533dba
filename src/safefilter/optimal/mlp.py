"""A smooth neural-network backup law fitted to the OCP's u*(x0) (paper Sec. V-B).

u_nn(x) = smooth_saturation( N(x / s) - N(0), u_min, u_max )

* N: an MLP (equinox) with ``depth`` hidden layers of ``width`` tanh units
  (paper: 2 x 35), input scaled by s (default: the state box half-widths);
* ``- N(0)``: the law vanishes at the origin *by construction*, so x = 0 stays
  an equilibrium of the closed loop (needed for a Lyapunov backup set);
* smooth_saturation (the library's c + r tanh((v - c)/r)) maps into the open
  input box: the result is a smooth (C-infinity) law into U, a valid backup
  law (Assumption 2) for the implicit filter, like ``LinearBackup(...).saturated``.

Its Jacobian, eq. (42), is what ``jax.jacfwd`` of the law computes (forward
mode propagates dy_{i+1} = diag(f'(.)) W_i dy_i with dy_0 = I, exactly (42));
the filter's sensitivity rollout (19) uses it through Jacobian-vector products.

Training: full-batch Adam (optax) with a cosine-decayed step size on the mean
squared error between u_nn(x) and u*(x) over the feasible OCP states,
optionally with an *anchor* term weight * |D(N)(0) + K|^2 pulling the
linearisation at 0 toward a given stabilising gain K (e.g. the LQR gain of the
cost (43)): see ``fit_mlp_backup``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..backup import smooth_saturation

_EXTRA_HINT = "pip install 'safefilter[optimal]'  (or: pip install equinox optax)"
_FORMAT = "safefilter-mlp-backup/1"


def _eqx():
    try:
        import equinox as eqx
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(f"the neural-network backup needs equinox: {_EXTRA_HINT}") from e
    return eqx


def _optax():
    try:
        import optax
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(f"training the neural-network backup needs optax: {_EXTRA_HINT}") from e
    return optax


def _make_net(n: int, m: int, width: int, depth: int, key):
    eqx = _eqx()
    return eqx.nn.MLP(in_size=n, out_size=m, width_size=width, depth=depth, activation=jnp.tanh,
                      dtype=jnp.float64, key=key)


def _raw(net, x, in_scale):
    """N(x / s) - N(0): the pre-saturation law, zero at the origin."""
    return net(x / in_scale) - net(jnp.zeros_like(x))


class MLPBackup:
    """Smooth backup law x -> (m,) from a fitted MLP; jit-able, differentiable (see module doc)."""

    def __init__(self, net, u_min, u_max, in_scale, hyper: dict):
        self.net = net
        self.lo = np.asarray(u_min, dtype=np.float64)
        self.hi = np.asarray(u_max, dtype=np.float64)
        self.in_scale = np.asarray(in_scale, dtype=np.float64)
        self.hyper = dict(hyper)
        self.n = int(self.in_scale.shape[0])
        self.m = int(self.lo.shape[0])

    def raw(self, x):
        """The law before saturation (zero at the origin)."""
        return _raw(self.net, jnp.asarray(x, jnp.float64), self.in_scale)

    def __call__(self, x):
        return smooth_saturation(self.raw(x), self.lo, self.hi)

    def jacobian(self, x):
        """Du_nn(x), shape (m, n): eq. (42) by forward-mode autodiff."""
        return jax.jacfwd(self)(jnp.asarray(x, jnp.float64))

    def gain_at_origin(self) -> np.ndarray:
        """K_eff = -Du_nn(0): the linear feedback the law behaves like near 0."""
        return -np.asarray(self.jacobian(jnp.zeros(self.n)))

    def __repr__(self):
        h = self.hyper
        return f"MLPBackup({self.n}->{h.get('width')}x{h.get('depth')} tanh->{self.m}, into [{self.lo}, {self.hi}])"


@dataclass(frozen=True)
class TrainReport:
    """How the MLP fit went (losses are mean squared input errors, in (input units)^2)."""

    samples: int
    steps: int
    final_loss: float  # MSE on the training data (after the last step)
    rmse: float
    max_abs_error: float
    anchor_loss: float  # |D(N)(0) + K|^2 (0 without an anchor)
    history: tuple  # (step, loss) every ``log_every`` steps
    train_time: float
    gain_at_origin: tuple

    def __str__(self):
        return (f"MLP fit on {self.samples} states, {self.steps} Adam steps in {self.train_time:.1f} s: "
                f"MSE {self.final_loss:.3e} (RMSE {self.rmse:.3f}, max |err| {self.max_abs_error:.3f}); "
                f"anchor loss {self.anchor_loss:.2e}; gain at 0 K_eff = {np.round(self.gain_at_origin, 3).tolist()}")


def fit_mlp_backup(states, targets, u_min, u_max, *, width: int = 35, depth: int = 2, steps: int = 5000,
                   lr: float = 3e-3, seed: int = 0, in_scale=None, anchor_K=None, anchor_weight: float = 1.0,
                   weights=None, log_every: int = 250, progress: bool = False) -> tuple[MLPBackup, TrainReport]:
    """Fit u_nn to (states (B, n), targets (B, m)) by full-batch Adam; deterministic given ``seed``.

    ``anchor_K`` (m, n): optional stabilising gain; adds
    ``anchor_weight * |D(N(./s))(0) + K|^2`` to the loss so that the law's
    linearisation at 0 is that of u = -K x (use when the data alone does not
    make the origin a stable equilibrium). ``weights`` (B,): per-sample loss weights.
    """
    eqx, optax = _eqx(), _optax()
    X = jnp.asarray(np.asarray(states, dtype=np.float64))
    Y = jnp.asarray(np.asarray(targets, dtype=np.float64).reshape(X.shape[0], -1))
    if X.ndim != 2 or X.shape[0] == 0:
        raise ValueError(f"states must be (B, n) with B > 0, got {X.shape}")
    if not (np.all(np.isfinite(np.asarray(X))) and np.all(np.isfinite(np.asarray(Y)))):
        raise ValueError("states/targets contain NaN/inf (pass only feasible OCP states)")
    n, m = X.shape[1], Y.shape[1]
    lo = np.asarray(u_min, dtype=np.float64).reshape(m)
    hi = np.asarray(u_max, dtype=np.float64).reshape(m)
    s = np.max(np.abs(np.asarray(X)), axis=0) if in_scale is None else np.asarray(in_scale, dtype=np.float64)
    s = np.where(s > 0, s, 1.0)
    w = jnp.ones(X.shape[0]) if weights is None else jnp.asarray(np.asarray(weights, dtype=np.float64))
    w = w / jnp.mean(w)
    K = None if anchor_K is None else jnp.asarray(np.asarray(anchor_K, dtype=np.float64).reshape(m, n))
    net = _make_net(n, m, int(width), int(depth), jax.random.PRNGKey(int(seed)))
    params, static = eqx.partition(net, eqx.is_inexact_array)

    def predict(p, x):
        return smooth_saturation(_raw(eqx.combine(p, static), x, s), lo, hi)

    def anchor(p):
        if K is None:
            return jnp.zeros(())
        J = jax.jacfwd(lambda x: _raw(eqx.combine(p, static), x, s))(jnp.zeros(n))
        return jnp.sum((J + K) ** 2)

    def loss_parts(p):
        err = jax.vmap(lambda x: predict(p, x))(X) - Y
        return jnp.mean(w * jnp.sum(err**2, axis=1)) / m, anchor(p)

    def loss(p):
        mse, an = loss_parts(p)
        return mse + anchor_weight * an

    sched = optax.cosine_decay_schedule(lr, int(steps), alpha=1e-2)
    opt = optax.adam(sched)
    state = opt.init(params)

    @jax.jit
    def step(p, st):
        val, g = jax.value_and_grad(loss)(p)
        upd, st = opt.update(g, st, p)
        return optax.apply_updates(p, upd), st, val

    t0 = time.perf_counter()
    history = []
    it = range(int(steps))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="MLP fit", unit="step", mininterval=0.5)
    for k in it:
        params, state, val = step(params, state)
        if k % log_every == 0 or k == int(steps) - 1:
            history.append((k, float(val)))
    mse, an = (float(v) for v in jax.jit(loss_parts)(params))
    net = eqx.combine(params, static)
    hyper = {"width": int(width), "depth": int(depth), "in_size": n, "out_size": m, "seed": int(seed)}
    law = MLPBackup(net, lo, hi, s, hyper)
    err = np.asarray(jax.vmap(law)(X)) - np.asarray(Y)
    rep = TrainReport(int(X.shape[0]), int(steps), mse, float(np.sqrt(np.mean(err**2))), float(np.max(np.abs(err))),
                      an, tuple(history), time.perf_counter() - t0, tuple(law.gain_at_origin().ravel()))
    return law, rep


def save_mlp_backup(path: str | Path, law: MLPBackup) -> Path:
    """Write the law: one JSON header line (architecture, bounds, scaling), then the
    weights via ``eqx.tree_serialise_leaves``."""
    eqx = _eqx()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"format": _FORMAT, **law.hyper, "u_min": law.lo.tolist(), "u_max": law.hi.tolist(),
              "in_scale": law.in_scale.tolist()}
    with open(path, "wb") as f:
        f.write((json.dumps(header) + "\n").encode())
        eqx.tree_serialise_leaves(f, law.net)
    return path


def load_mlp_backup(path: str | Path) -> MLPBackup:
    """Read a law written by ``save_mlp_backup`` (``eqx.tree_deserialise_leaves`` into a fresh skeleton)."""
    eqx = _eqx()
    with open(path, "rb") as f:
        header = json.loads(f.readline().decode())
        if header.get("format") != _FORMAT:
            raise ValueError(f"{path}: not a safefilter MLP backup file (format {header.get('format')!r})")
        skeleton = _make_net(header["in_size"], header["out_size"], header["width"], header["depth"],
                             jax.random.PRNGKey(0))
        net = eqx.tree_deserialise_leaves(f, skeleton)
    hyper = {k: header[k] for k in ("width", "depth", "in_size", "out_size", "seed") if k in header}
    return MLPBackup(net, header["u_min"], header["u_max"], header["in_scale"], hyper)
