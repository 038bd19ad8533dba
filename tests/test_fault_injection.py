"""Injected NaN faults on every filter and every QP path (issue #10, "done means").

A component of the safety function h, the model f, or the backup law is made
NaN in a region of the state space. At random states whose data touch the
region (the current state in it, or the backup rollout passing through it)
every filter must answer FALLBACK_NONFINITE with the backup law clipped into
U (its centre where the backup law itself is NaN); at states whose rollout
stays clear of it, the fault must not be reported.
"""

import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.filters import FilterStatus
from safefilter.flow import integrate

PI = np.pi
NONFINITE = int(FilterStatus.FALLBACK_NONFINITE)
T, DT = 1.0, 0.02
EDGE = {"h": 2.0, "f": 2.0, "backup": 3.3}  # the fault region is theta > EDGE (backup: outside the safety box)
CLEAR = 0.05  # rollouts deeper than this into the region must fault; rollouts farther than this away must not


def _faulty(pend, kind, component):
    """(system, safety, backup) of the pendulum with a NaN region of the given kind."""
    s, edge = pend.system, EDGE[kind]
    nan_at = lambda x: jnp.where(x[0] > edge, jnp.nan, 1.0)  # noqa: E731
    system, backup = s, pend.backup
    safety = sf.FunctionSet(lambda x: pend.safety.h(x), 2, bounds=pend.safety.bounds())
    if kind == "h":
        safety = sf.FunctionSet(lambda x: pend.safety.h(x).at[component].multiply(nan_at(x)), 2,
                                bounds=pend.safety.bounds())
    elif kind == "f":
        system = sf.ControlAffine(lambda x: s.f(x) * nan_at(x), s.g, s.u_min, s.u_max, n=2)
    else:
        backup = lambda x: pend.backup(x) * nan_at(x)  # noqa: E731
    return system, safety, backup


def _implicit(**kw):
    return lambda p, sys, safe, bk: sf.ImplicitFilter(sys, safe, bk, p.backup_set, T, DT, epsilon=0.02, **kw)


FILTERS = {
    "fold": _implicit(),
    "fold-paired-box": _implicit(),  # Box safety set (not for h faults: a Box cannot be NaN)
    "fold-verified": _implicit(fallback="verified", initial_rows="paper"),  # issue #17's verified fallback
    "interpolate": _implicit(interpolate=5),
    "daqp": _implicit(qp="daqp"),
    "qpax": _implicit(qp="qpax"),  # on a working set of rows (its default)
    "active-set": _implicit(qp="active_set"),
    "relaxed-in-jax": _implicit(relax=100.0),
    "relaxed-host": _implicit(qp="daqp", relax=100.0),
    "finite-time": lambda p, sys, safe, bk: sf.FiniteTimeFilter(sys, safe, bk, p.backup_set, T, DT, epsilon=0.02),
    "blend-ramp": lambda p, sys, safe, bk: sf.BlendingFilter(sys, safe, bk, p.backup_set, T, DT),
    "blend-damped": lambda p, sys, safe, bk: sf.BlendingFilter(sys, safe, bk, p.backup_set, T, DT,
                                                               switching="damped", interpolate=5),
    "explicit": lambda p, sys, safe, bk: sf.ExplicitCBFFilter(sys, safe, backup=bk),
    "explicit-relaxed": lambda p, sys, safe, bk: sf.RelaxedCBFFilter(sys, safe, backup=bk),
}
ROLLOUT_CHECKED = {"fold", "fold-paired-box", "fold-verified", "interpolate", "daqp", "qpax", "active-set", "relaxed-in-jax",
                   "relaxed-host", "blend-ramp", "blend-damped"}
CASES = [(name, kind) for name in FILTERS for kind in ("h", "f", "backup")
         if not (name == "fold-paired-box" and kind == "h")]


@pytest.mark.parametrize("name,kind", CASES)
def test_injected_nan_gives_the_backup_law(pend, name, kind):
    rng = np.random.default_rng(zlib.crc32(f"{name}-{kind}".encode()))
    component = int(rng.integers(0, 4))
    system, safety, backup = _faulty(pend, kind, component)
    if name == "fold-paired-box":
        safety = pend.safety
    filt = FILTERS[name](pend, system, safety, backup)
    if name.startswith("fold"):
        assert filt._fold and (filt._pairs is not None) == (name == "fold-paired-box")

    def expect_backup(x, u):
        ub = np.asarray(backup(jnp.asarray(x)))
        ub = np.clip(np.where(np.isfinite(ub), ub, 0.0), -1.5, 1.5)
        np.testing.assert_allclose(u, ub, atol=1e-12)

    edge = EDGE[kind]
    # (a) the current state in the fault region (theta up to 3.6: states outside the safety box are legal input)
    X = np.column_stack([rng.uniform(edge + 1e-3, 3.6, 12), rng.uniform(-2.0, 2.0, 12)])
    if kind == "h":  # a NaN h component only faults inside its region
        X[:, 0] = rng.uniform(edge + 1e-3, PI, 12)
    for x in X:
        u, info = filt(x, rng.uniform(-1.5, 1.5, 1))
        assert info.status == NONFINITE, (x, info)
        expect_backup(x, u)
    if name not in ROLLOUT_CHECKED:
        return
    # (b), (c): states outside the region, classified by an independent rollout of the faulty backup loop
    f_cl = system.closed_loop(backup) if kind != "h" else pend.system.closed_loop(pend.backup)
    X = np.column_stack([rng.uniform(0.0, edge - 1e-3, 300), rng.uniform(-PI, PI, 300)])
    traj = np.asarray(integrate(jax.jit(f_cl), jnp.asarray(X), DT / 4, int(round(4 * T / DT))))
    deepest = np.nanmax(np.where(np.isnan(traj[..., 0]), np.inf, traj[..., 0]), axis=1) - edge
    hits, misses = X[deepest > CLEAR], X[deepest < -CLEAR]
    assert len(hits) >= 5 and len(misses) >= 5
    for x in hits[:15]:
        u, info = filt(x, np.array([1.5]))
        assert info.status == NONFINITE, (x, info)
        expect_backup(x, u)
    for x in misses[:15]:
        u, info = filt(x, np.array([0.0]))
        assert info.status != NONFINITE, (x, info)
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.5)
