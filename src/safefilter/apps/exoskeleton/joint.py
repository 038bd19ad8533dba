"""Joint-based virtual guides, paper Sec. VII-C2, eqs. (58)-(62).

Each assisted joint (sagittal hip, knee of the swing leg) is idealised as

    J q'' = u_v + u_f(t) + u_ext,    u_ext in [w_min, w_max] unknown             (58)

with the state z = [q, q', t] (time as a state, eq. (51)), u_f(t) = alpha J
q_des''(t) the feed-forward of the gait (alpha = 1: full inertia
compensation), and u_v the filtered assistive torque in [-u_max, u_max].
The virtual guide (59) is h = 1 - ((q_des(t) - q) / q_bound(t))^2 over one
step t in [0, T_swing]; the backup law (61) is the PD law
u_b = Kp (q_des - q) + Kd (q_des' - q') (clipped to U; the torque rows below
keep the clip inactive along every backup trajectory the filter relies on),
and the filter (62) is the damped blending law with power 3 and u_des = 0
(transparent unless needed): ``safefilter.BlendingFilter``.

The safe backward image (60) is rolled out to the end of the step (the
backup set is {t >= T_swing}: once the step is over, this guide is done) and
is robust to every disturbance *signal* u_ext(.) in [w_min, w_max], not only
constants, by one of two routes chosen at construction (``robust``):

* ``"vertices"`` (the paper's two rollouts at w_min and w_max). Sound
  exactly when the impulse response g(t) from u_ext to q of the PD closed loop
  J e'' + Kd e' + Kp e = u_ext is >= 0 on [0, T]: then e_w(t) = e_min(t) +
  int g(t - s) (w(s) - w_min) ds lies between the two extreme rollouts and the
  guide, quasi-concave in e, is least at one of them. ``robust_condition``
  computes g on a fine grid (matrix exponential) and the filter refuses with
  a ValueError when g < 0 somewhere (an under-damped gain over a long
  horizon: a bang-bang u_ext then beats both constant extremes).
* ``"bound"``: one rollout at the mid disturbance w_mid and the exact
  reachable deviation of the linear closed loop under |w - w_mid| <= r,
  |e_w(t) - e_mid(t)| <= r int_0^t |g| <= r int_0^T |g| = delta_q, as a
  tightening of the guide: h = 1 - ((|e| + delta_q) / q_bound)^2. Sound for any
  gains; equal to the vertex route's worst case at t = T when g >= 0.
* ``"auto"`` (default): "vertices" when the condition holds, else "bound".

Torque rows: the rollout assumes the PD torque is not clipped, so the safety
set also holds 1 - ((|u_b| + delta_u) / u_max)^2 >= 0 with
delta_u = r int_0^T |Kp g + Kd g'| (u_b is a linear output of the same loop;
at the vertices the mid rollout is their average, so the row at both vertices
bounds every signal). ``margin`` narrows the tube the filter enforces (not the
one that is verified) to absorb the zero-order hold of a sampled controller.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from ..._config import ensure_x64
from ...filters import BlendingFilter
from ...rollouts import DisturbanceVertices
from ...sets import Box, FunctionSet
from ...systems import ControlAffine
from .gait import Gait
from .leg import LegParams, joint_inertias

JOINTS = ("hip", "knee")
SHAPES = ("constant", "funnel", "bottleneck", "bulge")
ROBUST = ("auto", "vertices", "bound")
DT = 0.02  # rollout step [s] (RK4; h is checked at every step: 0.02 s measured 140 us per call vs 230 us at 0.01)
CONTROL_DT = 0.005  # control period of the scenarios and campaigns [s] (200 Hz, zero-order hold)
EXTRA = 0.05  # rollouts run this long past the end of the step, so the end-of-step backup set is always reached


def default_horizon(t_end: float, dt: float) -> float:
    """The rollout horizon: the step plus EXTRA, rounded up to whole steps of dt."""
    return math.ceil((t_end + EXTRA) / dt - 1e-9) * dt


def tube(shape: str, width: float) -> Callable:
    """q_bound(s) over the step phase s in [0, 1] (rad): the guide shapes of Fig. 20 (width at its widest)."""
    if not (np.isfinite(width) and width > 0):
        raise ValueError(f"guide width must be a positive angle [rad], got {width!r}")
    w = float(width)
    if shape == "constant":
        return lambda s: w + 0.0 * s
    if shape == "funnel":  # wide at toe-off, 60 % as wide at heel strike (guides the foot placement)
        return lambda s: w * (1.0 - 0.4 * jnp.clip(s, 0.0, 1.0))
    if shape == "bottleneck":  # narrow at mid-swing (clearance), wide at both ends
        return lambda s: w * (1.0 - 0.4 * jnp.sin(np.pi * jnp.clip(s, 0.0, 1.0)) ** 2)
    if shape == "bulge":  # narrow at both ends, wide at mid-swing
        return lambda s: w * (0.6 + 0.4 * jnp.sin(np.pi * jnp.clip(s, 0.0, 1.0)) ** 2)
    raise ValueError(f"unknown guide shape {shape!r}; choose from {SHAPES}")


class ImpulseCheck(NamedTuple):
    """The robust condition of (60) for the PD closed loop, on [0, horizon]."""

    nonnegative: bool  # g(t) >= 0 on the grid: two constant-extreme rollouts bound every signal
    g_min: float  # least impulse response (rad / (N m s))
    g_min_time: float  # where
    int_abs_g: float  # int_0^T |g| dt: the sound deviation of q per N m of |w - w_mid|
    int_g: float  # int_0^T g dt (= the constant-extreme deviation at T)
    int_abs_torque: float  # int_0^T |Kp g + Kd g'| dt: the sound deviation of u_b per N m
    damping_ratio: float


def impulse_response(J: float, Kp: float, Kd: float, horizon: float, points: int = 4001):
    """(t, g, g') of J e'' + Kd e' + Kp e = delta(t) on a uniform grid of [0, horizon] (exact: matrix exponential)."""
    A = np.array([[0.0, 1.0], [-Kp / J, -Kd / J]])
    t = np.linspace(0.0, horizon, points)
    step = scipy.linalg.expm(A * (t[1] - t[0]))
    z = np.array([0.0, 1.0 / J])
    out = np.empty((points, 2))
    for k in range(points):
        out[k] = z
        z = step @ z
    return t, out[:, 0], out[:, 1]


def _integral_abs(t, y) -> float:
    """int |y| dt by the trapezoid rule on the fine grid, +0.5 % (the rule's error on these smooth
    responses is far below that; the factor makes the tightening an upper bound)."""
    a = np.abs(y)
    return float(1.005 * np.sum(0.5 * (a[1:] + a[:-1]) * np.diff(t)))


def robust_condition(J: float, Kp: float, Kd: float, horizon: float) -> ImpulseCheck:
    """Check the condition the two-rollout SBI (60) needs: g >= 0 on [0, horizon] (see the module docstring)."""
    t, g, dg = impulse_response(J, Kp, Kd, horizon)
    tol = 1e-12 * float(np.max(np.abs(g)))
    i = int(np.argmin(g))
    return ImpulseCheck(bool(g[i] >= -tol), float(g[i]), float(t[i]), _integral_abs(t, g),
                        float(np.sum(0.5 * (g[1:] + g[:-1]) * np.diff(t))), _integral_abs(t, Kp * g + Kd * dg),
                        float(Kd / (2.0 * np.sqrt(Kp * J))))


@dataclass(frozen=True)
class JointParams:
    """One assisted joint: inertia, PD gains (61), actuator and human torque bounds, feed-forward level."""

    name: str
    J: float  # kg m^2, human + exoskeleton about the joint (leg.joint_inertias)
    Kp: float  # N m / rad
    Kd: float  # N m s / rad
    u_max: float  # N m, |u_v| <= u_max
    w_min: float  # N m, human torque bounds of (58)
    w_max: float
    width: float  # rad, widest q_bound of the guide
    alpha: float = 1.0  # feed-forward u_f = alpha J q_des''

    def __post_init__(self):
        for k in ("J", "Kp", "Kd", "u_max", "width"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"JointParams.{k} must be positive and finite, got {v!r}")
        if not (np.isfinite(self.w_min) and np.isfinite(self.w_max) and self.w_min <= self.w_max):
            raise ValueError(f"human torque bounds must be finite with w_min <= w_max, got [{self.w_min}, {self.w_max}]")
        if not (np.isfinite(self.alpha) and 0 <= self.alpha <= 1):
            raise ValueError(f"feed-forward level alpha must be in [0, 1], got {self.alpha!r}")

    @property
    def w_mid(self) -> float:
        return 0.5 * (self.w_min + self.w_max)

    @property
    def w_radius(self) -> float:
        return 0.5 * (self.w_max - self.w_min)


#: PD natural frequencies of the backup law (61), critically damped (Kd = 2 sqrt(Kp J)) [rad/s]
OMEGA = (8.0, 12.0)
#: feed-forward level: the exoskeleton supplies 75 % of the gait's inertia torque ("partial assistance")
ALPHA = 0.75


def default_joints(leg: LegParams | None = None, gait: Gait | None = None) -> tuple[JointParams, JointParams]:
    """Hip and knee of the default user: inertias of the leg model at mid-swing (leg.joint_inertias); critically
    damped PD gains at OMEGA (hip 8 rad/s, knee 12 rad/s); actuator limits +-100 / +-70 N m; human torque
    bounds +-15 / +-8 N m; guide widths 8 / 15 deg; partial feed-forward alpha = ALPHA."""
    ensure_x64()  # the inertias come from jax.numpy: float64, as every filter computes
    Jh, Jk = joint_inertias(leg, gait)
    (wh, wk) = OMEGA
    hip = JointParams("hip", Jh, Kp=Jh * wh ** 2, Kd=2.0 * Jh * wh, u_max=100.0, w_min=-15.0, w_max=15.0,
                      width=float(np.deg2rad(8.0)), alpha=ALPHA)
    knee = JointParams("knee", Jk, Kp=Jk * wk ** 2, Kd=2.0 * Jk * wk, u_max=70.0, w_min=-8.0, w_max=8.0,
                       width=float(np.deg2rad(15.0)), alpha=ALPHA)
    return hip, knee


def joint_system(jp: JointParams, qdd_des: Callable) -> ControlAffine:
    """(58) on z = [q, q', t]: z' = [q', alpha q_des''(t) + u / J, 1] (u_ext enters as disturbance vertices)."""
    J, a = jp.J, jp.alpha
    f = lambda z: jnp.stack([z[1], a * qdd_des(z[2]), jnp.ones_like(z[2])])  # noqa: E731
    g = lambda z: jnp.array([[0.0], [1.0 / J], [0.0]])  # noqa: E731
    return ControlAffine(f, g, [-jp.u_max], [jp.u_max], n=3, name=f"exoskeleton {jp.name}")


@dataclass(frozen=True)
class PD:
    """u_b = clip(Kp (q_des - q) + Kd (q_des' - q'), -u_max, u_max), eq. (61); ``raw`` is the unclipped torque."""

    Kp: float
    Kd: float
    u_max: float
    q: Callable
    qd: Callable

    def raw(self, z):
        return self.Kp * (self.q(z[2]) - z[0]) + self.Kd * (self.qd(z[2]) - z[1])

    def __call__(self, z):
        return jnp.clip(self.raw(z), -self.u_max, self.u_max)[None]


class JointGuide:
    """The virtual-guide filter of one joint (58)-(62): a BlendingFilter with the robust SBI (60).

    ``filt(z, [0.0])`` -> (u_v, info), z = [q, q', t] with t the time since toe-off. ``robust_mode`` says
    which route (60) uses; ``check`` is the impulse-response condition; ``delta_q``, ``delta_u`` the
    tightenings. ``guide`` is the true (un-narrowed) guide set, ``safety`` what the filter enforces.
    """

    def __init__(self, jp: JointParams, *, gait: Gait | None = None, joint: int | None = None,
                 shape: str = "constant", robust: str = "auto", power: float = 3.0, zeta: float = 0.05,
                 margin: float = 0.02, horizon: float | None = None, dt: float = DT):
        ensure_x64()  # before any jax.numpy evaluation of the gait (sampling boxes, checks)
        if robust not in ROBUST:
            raise ValueError(f"robust must be one of {ROBUST}, got {robust!r}")
        if not 0 <= margin < 0.5:
            raise ValueError(f"margin must be a fraction of the tube in [0, 0.5), got {margin!r}")
        self.params, self.gait = jp, Gait() if gait is None else gait
        joint = JOINTS.index(jp.name) if joint is None else joint
        self.joint, self.shape = joint, shape
        T_end = self.gait.swing
        self.t_end = T_end
        horizon = default_horizon(T_end, dt) if horizon is None else float(horizon)
        if horizon + 1e-9 < T_end + dt:
            raise ValueError(f"horizon {horizon:g} s must exceed the step ({T_end:g} s) by at least dt = {dt:g}: "
                             "the rollout (60) runs to the end of the step")
        gait_ = self.gait
        q = lambda t: gait_.q(joint, t)  # noqa: E731
        qd = lambda t: gait_.q(joint, t, 1)  # noqa: E731
        qdd = lambda t: gait_.q(joint, t, 2)  # noqa: E731
        self.q_des, self.qd_des = q, qd
        self.check = robust_condition(jp.J, jp.Kp, jp.Kd, horizon)
        if robust == "vertices" and not self.check.nonnegative:
            raise ValueError(
                f"{jp.name}: the two-rollout robust SBI (60) is unsound for these gains: the impulse response "
                f"from u_ext to q of the PD closed loop (damping ratio {self.check.damping_ratio:.3g}) is "
                f"{self.check.g_min:.3g} < 0 at t = {self.check.g_min_time:.3g} s within the horizon "
                f"{horizon:g} s, so a bang-bang human torque beats both constant extremes. Use critically or "
                "over-damped gains (Kd >= 2 sqrt(Kp J)), a shorter horizon, or robust='bound'")
        self.robust_mode = ("vertices" if self.check.nonnegative else "bound") if robust == "auto" else robust
        r = jp.w_radius
        self.delta_q = 0.0 if self.robust_mode == "vertices" else r * self.check.int_abs_g
        self.delta_u = r * self.check.int_abs_torque
        self.q_bound = tube(shape, jp.width)
        self.law = PD(jp.Kp, jp.Kd, jp.u_max, q, qd)
        self.guide = FunctionSet(self._rows(0.0, 0.0, 1.0, torque=False), 3, bounds=self._box(horizon))
        self.safety = FunctionSet(self._rows(self.delta_q, self.delta_u, 1.0 - margin), 3, bounds=self._box(horizon))
        self.system = joint_system(jp, qdd)
        w = np.array([[0.0, jp.w_min / jp.J, 0.0], [0.0, jp.w_max / jp.J, 0.0]])
        vertices = w if self.robust_mode == "vertices" else np.array([[0.0, jp.w_mid / jp.J, 0.0]])
        inf = np.inf
        # S_b = {t >= T_swing} (the step is over): invariant (t' = 1) and inside the safety set (every row is 1
        # there) by construction, so the library's sampled backup-set checks are skipped
        self.backup_set = Box([-inf, -inf, T_end], [inf, inf, inf])
        width_tight = self._narrowest() * (1.0 - margin) - self.delta_q
        if width_tight <= 0:
            raise ValueError(f"{jp.name}: the guide ({shape}, narrowest {np.rad2deg(self._narrowest()):.3g} deg) is "
                             f"narrower than the robust deviation delta_q = {np.rad2deg(self.delta_q):.3g} deg the "
                             "human torque bound allows: widen the guide or stiffen the PD gains")
        with warnings.catch_warnings():  # the clip kinks u_b; the blending filter uses no derivative of u_b
            warnings.filterwarnings("ignore", message="the backup law is not smooth")
            self.filter = BlendingFilter(
                self.system, self.safety, self.law, self.backup_set, horizon, dt, switching="damped",
                power=power, zeta=zeta, scale=1.0, scale_b=EXTRA, domain=self._box(horizon), check_backup_set=False,
                rollout=DisturbanceVertices(vertices))

    def _box(self, horizon):
        """Sampling domain of z: the reference +- 3 guide widths, its speed +- 6 rad/s, t in [0, T + horizon]."""
        ts = np.linspace(0.0, self.t_end, 200)
        qs = np.asarray(self.gait.q(self.joint, ts))
        qds = np.asarray(self.gait.q(self.joint, ts, 1))
        w = 3.0 * self.params.width
        return (np.array([qs.min() - w, qds.min() - 6.0, 0.0]),
                np.array([qs.max() + w, qds.max() + 6.0, self.t_end + horizon]))

    def _narrowest(self) -> float:
        return float(np.min(np.asarray(self.q_bound(jnp.linspace(0.0, 1.0, 501)))))

    def _rows(self, delta_q: float, delta_u: float, narrow: float, torque: bool = True):
        """z -> rows of the safety set: guide (59) tightened by delta_q on a tube narrowed by ``narrow``, and the
        torque row; all 1 once the step is over (t >= T_swing)."""
        T_end, qb, u_max, law = self.t_end, self.q_bound, self.params.u_max, self.law
        q_des = self.q_des

        def rows(z):
            t = z[2]
            e = jnp.abs(q_des(t) - z[0])
            out = [1.0 - ((e + delta_q) / (narrow * qb(t / T_end))) ** 2]  # (59)
            if torque:
                out.append(1.0 - ((jnp.abs(law.raw(z)) + delta_u) / u_max) ** 2)
            return jnp.where(t < T_end, jnp.stack(out), 1.0)

        return rows

    def __call__(self, z, u_des=(0.0,)):
        return self.filter(np.asarray(z, dtype=np.float64), np.asarray(u_des, dtype=np.float64).reshape(1))

    @property
    def step(self):
        return self.filter.step

    def coverage(self, points: int = 61) -> np.ndarray:
        """The filter's normalised SBI value h (>= 0: inside) on the nominal trajectory at ``points`` phases of the
        step: where it is <= 0 the guide is too narrow there for the human torque bound (the filter can only
        apply u_b)."""
        ts = np.linspace(0.0, self.t_end * (1 - 1e-9), points)
        Z = jnp.stack([self.q_des(jnp.asarray(ts)), self.qd_des(jnp.asarray(ts)), jnp.asarray(ts)], 1)
        return np.asarray(jax.jit(jax.vmap(lambda z: self.step(z, jnp.zeros(1))[1].extra.h))(Z))

    def start(self, e0: float = 0.0, de0: float = 0.0) -> np.ndarray:
        """The state at toe-off with a tracking error (e0, de0) = (q - q_des, q' - q_des')."""
        return np.array([float(self.q_des(0.0)) + e0, float(self.qd_des(0.0)) + de0, 0.0])


def make_joint_guides(shape: str = "constant", *, joints: tuple[JointParams, JointParams] | None = None,
                      gait: Gait | None = None, **kw) -> tuple[JointGuide, JointGuide]:
    """(hip guide, knee guide) for the default user (default_joints) and gait."""
    gait = Gait() if gait is None else gait
    hip, knee = default_joints(gait=gait) if joints is None else joints
    return JointGuide(hip, gait=gait, joint=0, shape=shape, **kw), JointGuide(knee, gait=gait, joint=1, shape=shape, **kw)
