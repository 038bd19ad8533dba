"""What every filter shares: the status codes, the info record, and the
assemble -> solve -> check -> fall back pipeline around a QP backend."""

from __future__ import annotations

import enum
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._config import ensure_x64, warn_if_untuned
from ..qp import QPResult, QPStatus, get_backend
from ..systems import ControlAffine

Array = jax.Array

# A returned input counts as satisfying a constraint row a.u >= l when
# (l - a.u) / max(1, |a|) <= this. Used for every backend's answer.
FEASIBILITY_TOL = 1e-7


class FilterStatus(enum.IntEnum):
    """Why the filter returned what it returned."""

    OK = 0  # QP solved; all constraints hold at u
    RELAXED = 1  # hard QP infeasible; slack-relaxed QP used (info.slack > 0)
    FALLBACK_INFEASIBLE = 2  # QP infeasible: backup law u_b(x), clipped
    FALLBACK_SOLVER = 3  # solver failed / inaccurate / max iterations: backup law
    FALLBACK_NONFINITE = 4  # non-finite constraint data (e.g. rollout blew up): backup law
    FALLBACK_NOT_REACHED = 5  # finite-time filter: backup set not reached within T: backup law
    FALLBACK_TRANSVERSALITY = 6  # finite-time filter: transversality margin lost (cos~ < eps_b): backup law
    FAULT_INPUT = 7  # FaultTolerant wrapper: invalid x or u_des, backup law (at the last valid state)


class FilterInfo(NamedTuple):
    """Diagnostics of one filter call (a pytree: batches stack along axis 0)."""

    status: Array  # FilterStatus as int32
    slack: Array  # relaxation used (0 unless RELAXED)
    h_min: Array  # min over the backup rollout of h_i (eq. 17); explicit filters: min_i h_i(x)
    h_backup_end: Array  # h_b(x_T) at the end of the rollout (eq. 14); +inf for explicit filters
    n_active: Array  # constraints active at the returned u: QP rows and input bounds
    qp_iterations: Array  # solver iterations (0 for the closed-form interval solve)
    u_backup: Array  # u_b(x), the fallback input

    @property
    def status_name(self) -> str:
        """Status as text, e.g. 'OK' or 'FALLBACK_INFEASIBLE' (single calls)."""
        return FilterStatus(int(self.status)).name

    @property
    def fell_back(self):
        """True when the output is the backup law (any fallback or fault status)."""
        return self.status >= FilterStatus.FALLBACK_INFEASIBLE


class Assembly(NamedTuple):
    """A filter QP in standard form plus what the filter reports around it."""

    H: Array  # (d, d)
    c: Array  # (d,)
    A: Array  # (p, d): rows a_i with a_i . z >= l_i
    l: Array  # (p,)
    lb: Array  # (d,)
    ub: Array  # (d,)
    u_fallback: Array  # (m,) backup input, already inside U
    h_min: Array
    h_backup_end: Array


def class_k(alpha) -> Callable[[Array], Array]:
    """Extended class-K function from a positive gain (linear) or a callable."""
    if callable(alpha):
        return alpha
    a = float(alpha)
    if not np.isfinite(a) or a <= 0:
        raise ValueError(f"class-K gain must be positive and finite, got {alpha}")
    return lambda h: a * h


def _finish(xp, asm, z, qp_status, m, relaxed=None):
    """Check the QP answer, pick the output and status. Works with xp = numpy or jax.numpy.

    ``relaxed`` = (z_relaxed, slack, slack_ok) when a relaxed QP was solved.
    """
    A, l = asm.A, asm.l
    finite = xp.all(xp.isfinite(A)) & xp.all(xp.isfinite(l))
    scale = xp.maximum(1.0, xp.sqrt(xp.sum(A * A, axis=1)))

    viol = (l - xp.sum(A * z, axis=1)) / scale
    inside = xp.all(z >= asm.lb - 1e-9) & xp.all(z <= asm.ub + 1e-9)
    ok = xp.all(viol <= FEASIBILITY_TOL) & inside & xp.all(xp.isfinite(z)) & finite & (qp_status == QPStatus.SOLVED)
    fail_status = xp.where(
        ~finite,
        FilterStatus.FALLBACK_NONFINITE,
        xp.where(qp_status == QPStatus.INFEASIBLE, FilterStatus.FALLBACK_INFEASIBLE, FilterStatus.FALLBACK_SOLVER),
    )
    status = xp.where(ok, FilterStatus.OK, fail_status)
    u = xp.where(ok, z[:m], asm.u_fallback)
    slack = xp.zeros(())
    if relaxed is not None:
        zr, s, s_ok = relaxed
        use = ~ok & finite & s_ok & xp.all(xp.isfinite(zr))
        status = xp.where(use, FilterStatus.RELAXED, status)
        u = xp.where(use, zr[:m], u)
        slack = xp.where(use, s, 0.0)
    lo, hi = asm.lb[:m], asm.ub[:m]
    u = xp.clip(xp.where(xp.isfinite(u), u, 0.5 * (lo + hi)), lo, hi)
    z_out = xp.concatenate([u, z[m:]])
    n_active = (xp.sum(xp.abs((l - xp.sum(A * z_out, axis=1)) / scale) <= 1e-6)
                + xp.sum(xp.abs(u - lo) <= 1e-9) + xp.sum(xp.abs(u - hi) <= 1e-9))
    return u, status, slack, n_active, z_out


class Packer:
    """Flatten a pytree of float/int arrays into one float64 vector and back.

    Each output buffer of a jitted call costs microseconds on CPU; a filter
    call therefore returns one packed vector, unpacked in NumPy.
    """

    def __init__(self, fn, *example_args):
        out = jax.eval_shape(fn, *example_args)
        leaves, self.treedef = jax.tree.flatten(out)
        self.shapes = [l.shape for l in leaves]
        self.dtypes = [np.dtype(l.dtype) for l in leaves]
        self.sizes = [int(np.prod(sh)) for sh in self.shapes]
        self.offsets = np.cumsum([0] + self.sizes)

    @staticmethod
    def pack(tree) -> Array:
        return jnp.concatenate([jnp.ravel(l).astype(jnp.float64) for l in jax.tree.leaves(tree)])

    def unpack(self, flat: np.ndarray):
        leaves = []
        for off, size, sh, dt in zip(self.offsets, self.sizes, self.shapes, self.dtypes):
            v = flat[off:off + size]
            leaves.append(v.reshape(sh).astype(dt) if sh else dt.type(v[0]))
        return jax.tree.unflatten(self.treedef, leaves)


class CompiledFilter:
    """One compiled, packed entry point around a pure step, and the NumPy call contract.

    Subclasses define ``_step(x, u_des) -> (u, info)`` (pure JAX) and call
    ``_compile()``; ``step`` is then that pure function, for your own
    jit/vmap/scan. A subclass that cannot run fully in JAX passes
    ``host_stage`` (the pure part) and implements ``_host_solve``.
    """

    system: ControlAffine

    def _compile(self, host_stage=None):
        ensure_x64()
        warn_if_untuned()
        n, m = self._n, self._m = self.system.n, self.system.m
        xu = jax.ShapeDtypeStruct((n + m,), jnp.float64)
        self._host = host_stage is not None
        stage = self._step if host_stage is None else host_stage
        self.step = None if self._host else self._step
        fn = lambda xu: stage(xu[:n], xu[n:])  # noqa: E731
        self._packer = Packer(fn, xu)
        self._fast_unpack = not self._host and self._packer.treedef == jax.tree.structure(
            (jnp.zeros(m), FilterInfo(*([0] * len(FilterInfo._fields)))))
        # packed outputs, then a flag for non-finite input (checked inside the call: cheaper than in NumPy)
        self._compiled = jax.jit(lambda xu: jnp.concatenate(
            [Packer.pack(fn(xu)), jnp.where(jnp.all(jnp.isfinite(xu)), 0.0, 1.0)[None]]))

    def __call__(self, x, u_des):
        """u, info = filt(x, u_des): NumPy in, NumPy out. ValueError on bad shapes or NaN/inf."""
        xu = _fast_join(x, u_des, self._n, self._m)
        if xu is None:  # wrong shape or dtype: let the detailed checks say what
            self._check_inputs(x, u_des)
        out = np.asarray(self._compiled(xu))
        if out[-1]:  # non-finite x or u_des: the result is discarded, the checks say what
            self._check_inputs(x, u_des)
        if self._fast_unpack:
            return _unpack_step(out, self._m)
        if self._host:
            return self._host_solve(self._packer.unpack(out))
        return self._packer.unpack(out)

    def _check_inputs(self, x, u_des):
        self.system.check_state(x, "x")
        self.system.check_input(u_des, "u_des")
        raise ValueError("x and u_des must be real-valued")  # pragma: no cover


class QPFilter(CompiledFilter):
    """Base of the QP filters: subclasses define ``_assemble(x, u_des) -> Assembly``.

    With an in-JAX QP backend the whole call (assembly, QP, checks, fallback)
    is one compiled function and ``step`` its pure form; with a host backend
    (daqp, quadprog) the compiled part assembles the QP and the solve and
    checks run in NumPy (``step`` is None).
    """

    def _init_qp(self, qp, num_vars: int):
        self.qp = get_backend(qp, num_vars)
        self._compile(None if self.qp.in_jax else self._assemble)

    # -- pure JAX path ------------------------------------------------------
    def _relaxed(self, asm: Assembly):
        """(z, slack, ok) of the relaxed QP, or None when the filter does not relax."""
        return None

    def _step(self, x: Array, u_des: Array):
        asm = self._assemble(x, u_des)
        sol = self.qp.solve(asm.H, asm.c, asm.A, asm.l, asm.lb, asm.ub)
        u, status, slack, n_active, z = _finish(jnp, asm, sol.u, sol.status, self.system.m, self._relaxed(asm))
        return u, self._info(jnp, asm, status, self._slack(status, slack, z), n_active, sol.iterations)

    def _slack(self, status, slack, z):
        """What info.slack reports (subclasses with a relaxation variable override)."""
        return slack

    def _info(self, xp, asm, status, slack, n_active, iters):
        return FilterInfo(
            status=xp.asarray(status, xp.int32),
            slack=xp.asarray(slack, xp.float64),
            h_min=asm.h_min,
            h_backup_end=asm.h_backup_end,
            n_active=xp.asarray(n_active, xp.int32),
            qp_iterations=xp.asarray(iters, xp.int32),
            u_backup=asm.u_fallback,
        )

    # -- host path ----------------------------------------------------------
    def _host_relaxed(self, asm):
        return None

    def _host_solve(self, asm: Assembly):
        # unit-norm rows: host solvers misjudge feasibility of rows like 1e-10 u >= 5e-11
        nrm = np.sqrt(np.sum(asm.A * asm.A, axis=1))
        sc = np.where(nrm > 1e-12, nrm, 1.0)
        A, l = asm.A / sc[:, None], asm.l / sc
        try:
            sol = self.qp.solve(asm.H, asm.c, A, l, asm.lb, asm.ub)
            z = np.asarray(sol.u, dtype=np.float64).reshape(asm.c.shape)
        except Exception:  # a solver that raises is a failed solve: fall back, never propagate
            sol = QPResult(np.zeros(asm.c.shape), QPStatus.FAILED, 0)
            z = sol.u
        relaxed = None if sol.status == QPStatus.SOLVED else self._host_relaxed(asm)
        with np.errstate(invalid="ignore", over="ignore"):  # a garbage answer is judged, not warned about
            u, status, slack, n_active, z = _finish(np, asm, z, sol.status, self.system.m, relaxed)
        slack = np.asarray(self._slack(status, slack, z))
        return u, self._info(np, asm, status, slack, n_active, sol.iterations)



def _fast_join(x, u_des, n: int, m: int):
    """[x, u_des] as one float64 vector, or None if a shape or dtype is off (then re-checked slowly)."""
    if (type(x) is np.ndarray and type(u_des) is np.ndarray and x.dtype == np.float64
            and u_des.dtype == np.float64 and x.shape == (n,) and u_des.shape == (m,)):
        return np.concatenate((x, u_des))  # the common case, in one allocation
    try:
        x = np.asarray(x, dtype=np.float64)
        u_des = np.asarray(u_des, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if x.shape != (n,) or u_des.shape != (m,) and not (m == 1 and u_des.shape == ()):
        return None
    return np.concatenate((x, u_des.reshape(m)))


def _unpack_step(out: np.ndarray, m: int):
    """(u, FilterInfo) from the packed [u, status, slack, h_min, h_b, n_active, iters, u_backup]."""
    v = out.tolist()
    return out[:m], FilterInfo(int(v[m]), v[m + 1], v[m + 2], v[m + 3], int(v[m + 4]), int(v[m + 5]), out[m + 6:2 * m + 6])
