"""The scalable (blending) implicit safety filter, paper Sec. VI, eqs. (44)-(49), (66)-(67).

No QP and no sensitivities: the backup law is rolled out from x for the
horizon (n states instead of the n + n^2 of the implicit filter's (19)), the
SBI value h(x) is read off the rollout, and the output blends the backup
input into the (clipped) desired input with a weight lambda(h) that reaches 1
on the SBI boundary.
"""

from __future__ import annotations

import numbers
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..analysis import sbi_value_fn
from ..flow import check_interpolate
from ..problem import BackupProblem, UsesBackupProblem
from ..rollouts import NominalRollout
from ..sets import Set
from ..systems import ControlAffine
from .base import CompiledFilter, FilterInfo, FilterStatus, into_box

Array = jax.Array

SWITCHINGS = ("ramp6", "damped", "exp")

# A switching callable must give lambda(0, d) within this of 1 (eq. (45)) and
# values in [-tol, 1 + tol]; the filter then forces lambda = 1 at h <= 0 exactly.
_SWITCH_TOL = 1e-9
_PROBE_RATES = (-100.0, -10.0, -1.0, -0.1, 0.0, 0.1, 1.0, 10.0, 100.0)


class BlendingExtra(NamedTuple):
    """info.extra of the blending filter."""

    weight: Array  # lambda, the weight on u_b in (44) (1 under fallback and outside the SBI)
    h: Array  # the normalised SBI value min(h_{S_T} / scale, h_b / scale_b) (may be negative)
    dhdt: Array  # its rate along f(x) + g(x) clip(u_des) (0 when the switching does not use it)


def _positive(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not np.isfinite(value) or value <= 0:
        raise ValueError(f"{what} must be a positive finite number, got {value!r}")
    return float(value)


def _check_switching(fn: Callable) -> None:
    """Error unless fn(h, dhdt) is a traceable scalar map into [0, 1] with fn(0, .) = 1 (eq. (45))."""
    try:
        shape = jax.eval_shape(fn, jax.ShapeDtypeStruct((), jnp.float64), jax.ShapeDtypeStruct((), jnp.float64)).shape
    except Exception as e:
        raise ValueError(f"switching callable failed on scalar jax arrays (h, dhdt): {e}") from e
    if shape not in ((), (1,)):
        raise ValueError(f"switching callable must return a scalar lambda, got shape {shape}")
    rates = jnp.asarray(_PROBE_RATES)
    at_zero = np.asarray(jax.vmap(lambda d: jnp.reshape(fn(jnp.float64(0.0), d), ()))(rates))
    bad = np.nonzero(~(np.abs(at_zero - 1.0) <= _SWITCH_TOL))[0]
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"switching function violates (45): lambda(h=0, dhdt={_PROBE_RATES[i]:g}) = {at_zero[i]!r}, "
            "must be 1 (the output must equal the backup input on the SBI boundary)")
    H, D = np.meshgrid(np.linspace(0.0, 3.0, 31), np.asarray(_PROBE_RATES))
    vals = np.asarray(jax.vmap(lambda h, d: jnp.reshape(fn(h, d), ()))(jnp.asarray(H.ravel()), jnp.asarray(D.ravel())))
    out = ~((vals >= -_SWITCH_TOL) & (vals <= 1.0 + _SWITCH_TOL))
    if out.any():
        i = int(np.nonzero(out)[0][0])
        raise ValueError(f"switching function must return values in [0, 1]; lambda(h={H.ravel()[i]:g}, "
                         f"dhdt={D.ravel()[i]:g}) = {vals[i]!r}")


class BlendingFilter(UsesBackupProblem, CompiledFilter):
    """Scalable implicit safety filter (Sec. VI): blend u_b into u_des by the SBI value.

    Each call rolls the backup law out from x for ``horizon`` seconds
    (``integrator`` steps of ``dt``; the flow only, no sensitivity matrix) and
    evaluates the normalised SBI value

        h(x) = max(0, min(h_{S_T}(x) / scale, h_b(phi_T(x)) / scale_b))      (14), (17)

    with h_{S_T}(x) = min over the rollout states (t_k = k dt, k = 0..N) and i
    of h_i. ``scale`` puts the safety functions' units on a scale where h ~ 1
    means "well inside" (the pendulum app uses 1 rad); h_b is usually in other
    units (an ellipsoid's h_b = level - x'Px never exceeds ``level``), so it has
    its own ``scale_b`` (default: ``scale``). The output is

        u = clip_U( lambda u_b(x) + (1 - lambda) clip_U(u_des) )             (44)

    with the weight lambda in [0, 1] on the backup input from ``switching``:

    * ``"ramp6"`` (46): lambda = (1 - min(h, 1))^p (exactly 0 once h >= 1),
      p = ``power`` (default 6 as in (46); the exoskeleton's (62) uses 3).
    * ``"damped"`` (47)-(49), (62): lambda = sat_[0,1](lam + (1 - lam) lam_d), with
      lam = (1 - min(h, 1))^p (``power``), lam_d = -``zeta`` dh/dt, dh/dt = grad h(x) .
      (f(x) + g(x) clip_U(u_des)). The rate is one forward-mode ``jax.jvp`` of
      the rollout-min in that single direction: the rollout carries 2n numbers
      instead of n, still O(n) and not the O(n^2) of the full sensitivity. The
      min is non-smooth; the jvp differentiates the active branch (JAX splits
      ties evenly). As in the paper, lam_d acts also where h >= 1 (a fast
      decrease of h brings the backup in early); ``zeta`` is in seconds.
    * ``"exp"`` (66)-(67): weight on u_des 1 - exp(-3 h / ``delta``), i.e.
      lambda = exp(-3 h / delta) (delta = Delta_s - Delta_h of the paper, in
      units of the normalised h). Never exactly 0: u_des is always slightly
      blended.
    * a callable ``(h, dhdt) -> lambda`` in JAX (h normalised and >= 0, dhdt
      its time derivative as above; computed only then, by the same jvp).
      Checked at construction: lambda(0, d) = 1 for several d (eq. (45)) and
      values in [0, 1] (ValueError otherwise); clipped into [0, 1] at run time.

    Guarantee (Prop. 8): at h = 0 (the SBI boundary) and outside the SBI
    (h <= 0) the output is exactly u_b(x) (the filter forces lambda = 1 there,
    whatever the switching function returns), so inside the SBI the closed
    loop is a continuous selection of the sub-regulation map and stays in the
    SBI. The rollout is sampled at the integration steps without the Theorem 1
    tightening, so between samples the continuous backup flow may dip below a
    constraint by up to about L_h L_phi dt / 2. The filter is more conservative
    than the QP-based ``ImplicitFilter``: on the boundary it forces u = u_b,
    where the QP allows a set of inputs.

    Call contract as the QP filters: ``u, info = filt(x, u_des)`` (NumPy,
    ValueError on bad shapes or NaN/inf), ``filt.step`` the pure JAX function
    (for jit/vmap/scan, ``safefilter.simulate_batch``); ``params``,
    ``param_range`` and ``rollout`` as for ImplicitFilter (with disturbance
    vertices h is the least over the vertices' rollouts). ``info`` fields:
    status OK, or FALLBACK_NONFINITE when the rollout (or the rate) is
    non-finite (then u = u_b(x) clipped into U); slack = 0 (nothing is
    relaxed); h_min = h_{S_T}(x) (17) and h_backup_end = h_b(phi_T(x)) (14),
    both unnormalised; n_active = 0, qp_iterations = 0; u_backup = u_b(x)
    clipped into U; ``info.extra`` a BlendingExtra: **weight** lambda on u_b
    (1 under fallback), the normalised h and its rate dh/dt (0 when the
    switching does not use it).

    Args:
        system: The control-affine system (1).
        safety: Safety set S (4): a Set, or a callable ``h(x) -> (N_s,)``.
        backup: Backup law ``u_b(x) -> (m,)`` (or ``u_b(x, p)``), smooth and into U.
        backup_set: Backup set S_b: a Set or a callable ``h_b(x)``.
        horizon: Rollout horizon T, in seconds.
        dt: Rollout step, in seconds; ``horizon / dt`` must be a whole number of steps.
        switching (str | Callable): ``'ramp6'`` (default), ``'damped'``, ``'exp'`` or a callable ``(h, dhdt) ->
            lambda``.
        scale: Positive normaliser of the safety functions h_i (their units). Default 1.0.
        scale_b: Positive normaliser of h_b; default None: ``scale``.
        zeta: Rate gain of ``'damped'``, in seconds, >= 0. Default 0.3.
        delta: Width of ``'exp'`` in units of the normalised h, > 0. Default 1.0.
        power: Exponent p of ``'ramp6'``/``'damped'``, > 0. Default 6.0.
        integrator: ``'rk4'`` (default), ``'heun'`` or ``'euler'``.
        interpolate: Dense-output factor (RK steps of c dt, h checked every dt); a positive divisor
            of the steps. Default 1.
        domain (tuple | None): Sampling box ``(lower, upper)`` of two ``(n,)`` arrays for the checks; default None:
            the safety set's bounding box.
        check_backup_set: Sample S_b at construction (in S, invariant). Default True.
        params (Any): Example pytree of per-call parameters; default None: none.
        param_range (tuple | None): ``(lower, upper)`` pytrees bounding the parameters; default None.
        rollout: NominalRollout (default), ExactClosedLoop or DisturbanceVertices.

    Raises:
        ValueError: Non-positive ``scale``/``scale_b``/``delta``/``power``, negative ``zeta``, an unknown
            or invalid ``switching``, a bad ``interpolate``/``integrator``/``domain``, or a failed
            backup-set check.
        TypeError: ``rollout`` is not a rollout strategy.
    """

    def __init__(self, system: ControlAffine, safety: Set | Callable, backup: Callable, backup_set: Set | Callable,
                 horizon: float, dt: float, *, switching="ramp6", scale: float = 1.0, scale_b: float | None = None,
                 zeta: float = 0.3, delta: float = 1.0, power: float = 6.0, integrator: str = "rk4",
                 interpolate: int = 1,
                 domain=None, check_backup_set: bool = True, params=None, param_range=None,
                 rollout: NominalRollout | None = None):
        self.scale = _positive(scale, "scale")
        self.scale_b = self.scale if scale_b is None else _positive(scale_b, "scale_b")
        if isinstance(zeta, bool) or not isinstance(zeta, numbers.Real) or not np.isfinite(zeta) or zeta < 0:
            raise ValueError(f"zeta must be a finite number >= 0, got {zeta!r}")
        self.zeta = float(zeta)
        self.delta = _positive(delta, "delta")
        self.power = _positive(power, "power")  # 6 in (46), (48); 3 in the exoskeleton's (62)
        self.switching = switching
        self._lambda, self._uses_rate = self._switching_fn(switching)
        self.problem = BackupProblem(system, safety, backup, backup_set, horizon, dt, integrator=integrator,
                                     domain=domain, check_backup_set=check_backup_set, params=params,
                                     param_range=param_range, rollout=rollout)
        self.param_spec = self.problem.params
        self.interpolate = check_interpolate(interpolate, self.steps)  # RK steps of c dt, h checked every dt
        self._compile()

    def values(self, x0, p=None):
        """(h_{S_T}(x0) (17), h_b(phi_T(x0)) (14)), unnormalised: the least over disturbance vertices.

        Args:
            x0 (array_like): State, shape ``(n,)``.
            p (Any): Per-call parameters (when built with ``params``), else None.

        Returns:
            (tuple[Array, Array]): ``(h_S_T, h_b_end)``, two scalar JAX arrays.
        """
        _, hs, hb = self._h_scaled(x0, p)
        return hs, hb

    def _switching_fn(self, switching):
        """(lambda(h, dhdt), whether it needs dh/dt)."""
        power = self.power
        ramp = lambda h: (1.0 - jnp.minimum(h, 1.0)) ** power  # noqa: E731  (46), (48); (62) uses power 3
        if callable(switching):
            _check_switching(switching)
            return (lambda h, d: jnp.reshape(switching(h, d), ())), True
        if switching == "ramp6":
            return (lambda h, d: ramp(h)), False
        if switching == "damped":
            zeta = self.zeta

            def damped(h, d):  # (47), (49)
                lam = ramp(h)
                return jnp.clip(lam + (1.0 - lam) * (-zeta * d), 0.0, 1.0)

            return damped, True
        if switching == "exp":
            delta = self.delta
            return (lambda h, d: jnp.exp(-3.0 * h / delta)), False  # (67): 1 - lambda_perf
        raise ValueError(f"switching must be one of {SWITCHINGS} or a callable (h, dhdt) -> lambda, got {switching!r}")

    def _scaled_fn(self, pb, field):
        """x0 -> (H, h_{S_T}, h_b(phi_T)) of one rollout of ``field``, H = min(h_S_T / scale, h_b / scale_b)."""
        one = sbi_value_fn(field, pb.safety, pb.backup_set, self.dt, self.steps, self.integrator, self.interpolate)

        def scaled(x0):
            hs, hb = one(x0)
            return jnp.minimum(hs / self.scale, hb / self.scale_b), hs, hb

        return scaled

    def _h_scaled(self, x0, p=None, pb=None):
        """(H, h_{S_T}, h_b(phi_T)), each the least over the disturbance vertices."""
        pb = self.problem.bind(p) if pb is None else pb
        return tuple(jnp.min(v) for v in pb.over_vertices(lambda field: self._scaled_fn(pb, field)(x0)))

    def _h_and_rate(self, x, direction, pb):
        """(H, dH/dt along ``direction``, h_{S_T}, h_b(phi_T)), each the least over the disturbance vertices.

        With vertices the rate is the derivative of the active vertex's rollout, the branch jax.jvp of
        the min would differentiate (ties aside): every vertex is rolled out once and only the active
        one again with its tangent (V rollouts + 1 jvp instead of V jvps; the exoskeleton's foot guide,
        4 vertices, measured 1.7x faster).
        """
        if not self._uses_rate:
            H, hs, hb = self._h_scaled(x, pb=pb)
            return H, jnp.zeros(()), hs, hb
        if pb.vertices is None:
            (H, hs, hb), (dH, _, _) = jax.jvp(self._scaled_fn(pb, pb.f_cl), (x,), (direction,))
            return H, dH, hs, hb
        Hj, hs, hb = pb.over_vertices(lambda field: self._scaled_fn(pb, field)(x))
        active = pb.vertex_field(jnp.asarray(pb.vertices)[jnp.argmin(Hj)])
        _, (dH, _, _) = jax.jvp(self._scaled_fn(pb, active), (x,), (direction,))
        # a non-finite vertex rollout makes H NaN (the min propagates it) and the caller falls back
        return jnp.min(Hj), dH, jnp.min(hs), jnp.min(hb)

    def _step(self, x, u_des, p=None):
        pb = self.problem.bind(p)
        s = pb.system
        ud = s.clip(u_des)
        ub = s.clip(pb.backup(x))
        # the rate, when used, along one tangent direction f(x) + g(x) u_des through the rollout
        H, dH, hs, hb = self._h_and_rate(x, s.dynamics(x, ud), pb)
        h = jnp.maximum(H, 0.0)
        lam = jnp.clip(self._lambda(h, dH), 0.0, 1.0)
        finite = jnp.isfinite(H) & jnp.isfinite(dH) & jnp.isfinite(lam) & jnp.all(jnp.isfinite(ub))
        lam = jnp.where(finite & (H > 0), lam, 1.0)  # (45) exactly; outside the SBI / on trouble: u_b
        u = jnp.where(lam >= 1.0, ub, lam * ub + (1.0 - lam) * ud)
        u = into_box(jnp, u, jnp.asarray(s.u_min), jnp.asarray(s.u_max))
        status = jnp.where(finite, FilterStatus.OK, FilterStatus.FALLBACK_NONFINITE)
        return u, FilterInfo(
            status=jnp.asarray(status, jnp.int32), slack=jnp.zeros(()), h_min=hs, h_backup_end=hb,
            n_active=jnp.int32(0), qp_iterations=jnp.int32(0), u_backup=ub,
            extra=BlendingExtra(weight=lam, h=H, dhdt=dH),
        )
