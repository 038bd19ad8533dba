"""The manipulator's implicit filter, paper Sec. VII-B, eqs. (51)-(57).

* State x = [q, qd, t] (51): 13 states, 6 torque inputs |tau_i| <= tau_max,i. f = [qd; -M^-1 b; 1],
  g = [0; M^-1; 0] from safefilter.robots (own JAX chain, matched to Pinocchio in the tests).
* Backup law (57): a_des = -k_p c tanh((q_j - q_d,j) / c) - k_d qd_j on joints 2, 3 (a PD whose
  position term saturates at k_p c), a_des = -k_r qd on the others (brought to rest), and
  u_b = RNEA(q, qd, a_des). Then f + g u_b = [qd; a_des; 1] exactly, whatever the torques: the
  filter rolls out that closed form (``ExactClosedLoop``) and keeps u_b inside U along the backup
  trajectory with the rows 1 - (tau_b,i / tau_max,i)^2 >= 0 (part of the safety set).
* Backup set (53), made invariant: on joints 2, 3 the sublevel set
  k_p c^2 log cosh(e / c) + ed^2 / 2 <= k_p c^2 log cosh(pi/12 / c) of the PD's energy (it never
  increases: dV/dt = -k_d ed^2), which lies inside (53)'s box |e| <= pi/12; on the other joints
  |qd_j| <= w (their speeds only decay). (53) itself bounds no velocity and is not invariant.
* Human (54): a single integrator with speed <= v_max measured at (a0, b0) (per-call params, no
  rebuild); the clock t restarts at each measurement. Its reachable set at time t is the body (radius
  r0, height H) grown by v_max t horizontally: a vertical capsule (default; it contains that cylinder)
  or the ellipsoid of the corrected (54) (``shape='ellipsoid'``). Every collision sphere k of the robot
  (centre p_k(q) by the forward kinematics, radius rho_k) gives h_k = dist(p_k, core) - (r0 + v_max t
  + rho_k), its gradient by autodiff of the kinematics (55)-(56).
* Safety set: Union(backup box (53), complement of the human set) (the paper's choice), intersected with
  the torque rows. Many components: the filter uses the verified reduced path (filters/reduced.py),
  which gets every human and torque row at all constraint times from ``BatchedRows.rates``: one
  elementwise structure-of-arrays pass over the states (soa.py) instead of a JVP per state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ...filters import ImplicitFilter
from ...robots import forward_dynamics, mass_matrix_inverse, points, rnea
from ...rollouts import ExactClosedLoop
from ...sets import Box, FunctionSet, Set, Union
from ...systems import ControlAffine
from .soa import columns as soa_columns, points as soa_points, rnea as soa_rnea
from .model import Arm

N_Q = 6
N_X = 2 * N_Q + 1  # [q, qd, t]


@dataclass(frozen=True)
class Human:
    """The human worker of (54): body radius r0 and height H (m), top speed v_max (m/s).

    ``shape``: 'capsule' (points within r of the vertical segment [0, H] above (a0, b0): contains the
    cylinder of radius r and height H) or 'ellipsoid' (the corrected (54): semi-axes r, r, H/2
    centred at height H/2; does not contain the cylinder's rim).
    """

    r0: float = 0.3
    height: float = 1.8
    v_max: float = 1.0
    shape: str = "capsule"

    def radius(self, t):
        """r(t) = r0 + v_max t: the reachable set's horizontal radius t seconds after a measurement."""
        return self.r0 + self.v_max * t

    def clearance(self, P, rho, center, t):
        """Signed clearance of spheres (centres P (K, 3), radii rho (K,)) from the reachable set at time t.

        >= 0 iff the sphere does not meet the set (capsule: exactly; ellipsoid: for the inflated
        ellipsoid with semi-axes r + rho, r + rho, H/2 + rho, which contains the sphere-swept set).
        """
        return self.clearance_xyz(P[:, 0], P[:, 1], P[:, 2], rho, center, t)

    def clearance_xyz(self, px, py, pz, rho, center, t):
        """``clearance`` with the centres' coordinates given separately (any shapes broadcasting with rho and t:
        (K, B) over B states in the structure-of-arrays rows)."""
        dx, dy = px - center[0], py - center[1]
        r = self.radius(t) + rho
        if self.shape == "capsule":
            dz = pz - jnp.clip(pz, 0.0, self.height)
            return jnp.sqrt(dx * dx + dy * dy + dz * dz + 1e-12) - r
        c = self.height / 2.0 + rho
        # (a - a0)^2 + (b - b0)^2 + (z - H/2)^2 r^2 / (H/2)^2 - r^2 >= 0, in units of length via r:
        scaled = dx * dx + dy * dy + (pz - self.height / 2.0) ** 2 * (r / c) ** 2
        return jnp.sqrt(scaled + 1e-12) - r


CHUNKS = 2  # the states are evaluated in this many chunks, a loop (why: _in_chunks)


def _in_chunks(fn, X, *more):
    """fn(X, *more) -> pytree of N arrays (B,), evaluated as a loop over CHUNKS chunks of the B states, each
    leaf list stacked to (N, B) after it.

    Why a loop: XLA CPU fuses an elementwise pass into each of its consumers (a transpose, a stack,
    every check of the reduced path) and recomputes it there, element by element (measured 3-10x
    slower); the outputs of a loop are materialised once. With 2 iterations the loop is not simplified
    away, and each still vectorises over half the states. The rows are stacked after the loop, not
    inside it: a stack of one unrolled pass's outputs recomputes the pass for every output.
    """
    B = X.shape[0]
    size = -(-B // CHUNKS)
    pad = lambda A: jnp.concatenate([A, jnp.repeat(A[-1:], CHUNKS * size - B, axis=0)])  # noqa: E731
    parts = tuple(pad(A).reshape((CHUNKS, size) + A.shape[1:]) for A in (X,) + more)
    out = jax.lax.map(lambda a: fn(*a), parts)
    return _stack_rows(out, B)


def _stack_rows(out, B):
    """(lists of N arrays (CHUNKS, size)) -> (N, B) arrays, for a list or a tuple of lists."""
    if isinstance(out, list):
        return jnp.stack(out).reshape(len(out), -1)[:, :B]
    return tuple(_stack_rows(o, B) for o in out)


class BatchedRows(Set):
    """A set of few components whose h at many states (``h_batch``, ``rates``) is one structure-of-arrays pass.

    ``h(x)`` (one state: construction checks, Jacobians of kept rows) uses ``safefilter.robots``;
    ``h_batch`` and ``rates`` (every component at every constraint time, along the reduced path's
    directions) use ``soa.py``, and ``rates`` is the JVP of that elementwise pass: one fused loop over
    the states instead of one JVP of a ``lax.scan`` per state (BENCHMARKS.md, "Filter call: IRB 6640").
    The two paths compute the same function (tests/test_manipulator.py checks them against each other).

    Args:
        h_one: ``h(x, p) -> (N,)`` for one state (x (n,)).
        h_soa: ``h(X, p) -> N arrays (B,)`` for states X (B, n), elementwise over them.
        n: State dimension.
        bounds (tuple): Box (lo, hi) containing the set (sampling domain).
        parametric: Whether h takes the per-call parameters p (``bind(p)`` first).
        p (Any): Bound parameters (internal).
    """

    def __init__(self, h_one: Callable, h_soa: Callable, n: int, bounds: tuple, parametric: bool, p=None):
        self._one, self._soa, self.n, self._bounds = h_one, h_soa, int(n), bounds
        self.parametric, self._p = parametric and p is None, p

    def _params(self):
        if self.parametric:
            raise TypeError("this set takes per-call parameters: evaluate set.bind(p), or give the filter params=...")
        return self._p

    def h(self, x):
        return self._one(x, self._params())

    def h_batch(self, X):
        p = self._params()
        return _in_chunks(lambda X: list(self._soa(X, p)), X)

    def rates(self, X, W):
        p = self._params()
        return _in_chunks(lambda X, W: jax.jvp(lambda X: list(self._soa(X, p)), (X,), (W,)), X, W)

    def bind(self, p) -> "BatchedRows":
        return BatchedRows(self._one, self._soa, self.n, self._bounds, True, p) if self.parametric else self

    def bounds(self):
        return self._bounds[0].copy(), self._bounds[1].copy()


@dataclass(frozen=True)
class Gains:
    """Backup law (57) gains: PD on joints 2, 3 (k_p, k_d, position saturation c in rad), damping k_r on the
    others; ``w`` the speed bound of the backup set on the other joints (rad/s)."""

    kp: float = 9.0
    kd: float = 6.0
    c: float = 0.6
    kr: float = 1.5
    w: float = 0.2


class ManipulatorFilter:
    """Builds the pieces of the manipulator problem for an Arm and a Human (see the module docstring).

    Args:
        arm: The arm (model.py).
        human: The human model. Default Human().
        gains: Backup gains. Default Gains().
    """

    def __init__(self, arm: Arm, human: Human = Human(), gains: Gains = Gains()):
        self.arm, self.human, self.gains = arm, human, gains
        self.chain = arm.chain
        self.pd = np.array([1, 2])  # joints 2 and 3 (0-based)
        self.rest = np.array([0, 3, 4, 5])
        tau = arm.tau_max
        f = lambda x: jnp.concatenate([x[N_Q:2 * N_Q], forward_dynamics(self.chain, x[:N_Q], x[N_Q:2 * N_Q],  # noqa: E731
                                                                        jnp.zeros(N_Q)), jnp.ones(1)])
        g = lambda x: jnp.concatenate([jnp.zeros((N_Q, N_Q)), mass_matrix_inverse(self.chain, x[:N_Q]),  # noqa: E731
                                       jnp.zeros((1, N_Q))])
        self.system = ControlAffine(f, g, -tau, tau, n=N_X, name=f"{arm.name} (51)")

    # -- backup law (57) --------------------------------------------------------------------------
    def a_des(self, x):
        """Desired accelerations of (57), shape (6,) (or (6, B) for states x (13, B), columns).

        Written with a mask, not a scatter into the PD joints: it runs in every RK stage of the rollout.
        """
        gn, q, qd = self.gains, x[:N_Q], x[N_Q:2 * N_Q]
        shape = (N_Q,) + (1,) * (jnp.ndim(x) - 1)
        is_pd = np.zeros(N_Q, bool)
        is_pd[self.pd] = True
        centre = np.zeros(N_Q)
        centre[self.pd] = self.arm.backup_q
        pd = -gn.kp * gn.c * jnp.tanh((q - centre.reshape(shape)) / gn.c) - gn.kd * qd
        return jnp.where(is_pd.reshape(shape), pd, -gn.kr * qd)

    def backup(self, x):
        """u_b = RNEA(q, qd, a_des(q, qd)) (57), N m."""
        return rnea(self.chain, x[:N_Q], x[N_Q:2 * N_Q], self.a_des(x))

    def closed_loop(self, x):
        """The exact backup closed loop [qd; a_des; 1] (= f + g u_b wherever evaluated)."""
        return jnp.concatenate([x[N_Q:2 * N_Q], self.a_des(x), jnp.ones(1)])

    # -- sets ----------------------------------------------------------------------------------------
    def energy(self, x):
        """PD energy k_p c^2 log cosh(e / c) + ed^2 / 2 of joints 2, 3, shape (2,)."""
        gn = self.gains
        e = x[self.pd] - jnp.asarray(self.arm.backup_q)
        ed = x[N_Q + self.pd]
        z = jnp.abs(e / gn.c)
        logcosh = z + jnp.log1p(jnp.exp(-2.0 * z)) - np.log(2.0)  # stable log cosh
        return gn.kp * gn.c ** 2 * logcosh + 0.5 * ed * ed

    def backup_set(self) -> FunctionSet:
        """S_b: the PD energy of joints 2, 3 below its value at |e| = pi/12 (inside (53)), |qd_j| <= w elsewhere."""
        gn, half = self.gains, self.arm.backup_half
        z = half / gn.c
        level = gn.kp * gn.c ** 2 * (z + np.log1p(np.exp(-2 * z)) - np.log(2.0))
        lo, hi = self.domain()
        lo[self.pd] = self.arm.backup_q - half
        hi[self.pd] = self.arm.backup_q + half
        spd = np.sqrt(2 * level)
        lo[N_Q + self.pd], hi[N_Q + self.pd] = -spd, spd
        lo[N_Q + self.rest], hi[N_Q + self.rest] = -gn.w, gn.w

        def h_b(x):
            v = x[N_Q + self.rest]
            return jnp.concatenate([(level - self.energy(x)) / level, 1.0 - (v / gn.w) ** 2])

        return FunctionSet(h_b, N_X, bounds=(lo, hi))

    def backup_box(self) -> Box:
        """(53): q2, q3 within ``backup_half`` of ``backup_q`` (4 rows), no other coordinate constrained."""
        lo, hi = np.full(N_X, -np.inf), np.full(N_X, np.inf)
        lo[self.pd], hi[self.pd] = self.arm.backup_q - self.arm.backup_half, self.arm.backup_q + self.arm.backup_half
        return Box(lo, hi)

    def sphere_centres(self, q):
        """Centres of the collision spheres, (K, 3) (forward kinematics (55))."""
        return points(self.chain, q, self.arm.sphere_link, self.arm.sphere_offset)

    def sphere_centres_soa(self, X):
        """Sphere centres at states X (B, n): K tuples (x, y, z) of arrays (B,) (soa.py, structure of arrays)."""
        XT = soa_columns(X)
        return soa_points(self.chain, list(XT[:N_Q]), self.arm.sphere_link, self.arm.sphere_offset)

    def human_set(self) -> BatchedRows:
        """Complement of the human's reachable set (54): one component per collision sphere; params ``p['human']``."""
        rho = jnp.asarray(self.arm.sphere_radius)

        def h(x, p):
            return self.human.clearance(self.sphere_centres(x[:N_Q]), rho, p["human"], x[2 * N_Q])

        def h_soa(X, p):  # K arrays (B,)
            t, c = X[:, 2 * N_Q], p["human"]
            P = self.sphere_centres_soa(X)
            return [self.human.clearance_xyz(*p_k, r, c, t) for p_k, r in zip(P, self.arm.sphere_radius)]

        return BatchedRows(h, h_soa, N_X, self.domain(), parametric=True)

    def torque_set(self) -> BatchedRows:
        """u_b inside U: 1 - (tau_b,i / tau_max,i)^2 >= 0, 6 components."""
        tau = jnp.asarray(self.arm.tau_max)

        def h(x, p):
            return 1.0 - (self.backup(x) / tau) ** 2

        def h_soa(X, p):  # 6 arrays (B,): RNEA of (57), structure of arrays
            XT = soa_columns(X)  # (n, B): its rows feed the unrolled pass
            A = self.a_des(XT)
            t = soa_rnea(self.chain, list(XT[:N_Q]), list(XT[N_Q:2 * N_Q]), list(A))
            return [1.0 - (ti / mx) ** 2 for ti, mx in zip(t, self.arm.tau_max)]

        return BatchedRows(h, h_soa, N_X, self.domain(), parametric=False)

    def safety_set(self):
        """Union(backup box (53), human complement) intersected with the torque rows."""
        return Union(self.backup_box(), self.human_set()) & self.torque_set()

    def domain(self, t_max: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
        """Sampling box: joint ranges (|q1| <= pi/2 for the work cell in front), speed limits, t in [0, t_max]."""
        a = self.arm
        lo = np.concatenate([a.q_lo, -a.qd_max, [0.0]])
        hi = np.concatenate([a.q_hi, a.qd_max, [t_max]])
        lo[3:6], hi[3:6] = np.maximum(lo[3:6], -np.pi), np.minimum(hi[3:6], np.pi)
        return lo, hi

    def make(self, horizon: float = 1.5, dt: float = 0.01, *, human_example=(6.0, 0.0), alpha: float = 5.0,
             **kw) -> ImplicitFilter:
        """The ImplicitFilter (21) with the exact closed-loop rollout and the verified reduced QP path.

        Args:
            horizon: Backup horizon T, s (paper: 1.5).
            dt: Rollout step, s (paper: 0.01).
            human_example (tuple): The human position the construction checks and Theorem 1 margins are sampled
                with (the margins bound rates of h, which do not depend on where the human stands: each h_k
                is 1-Lipschitz in the sphere's position). A ``param_range`` (in ``kw``) samples more
                positions, at ~2 min of construction each on a loaded 2-core machine.
            alpha: Class-K gain of (21b) (1/s).
            **kw (Any): Passed to ImplicitFilter (e.g. ``rows_per_step``, ``epsilon``).

        Returns:
            The filter; call it as ``filt(x, u_des, params={'human': [a0, b0]})``.
        """
        p0 = {"human": np.asarray(human_example, dtype=np.float64)}
        opts = dict(alpha=alpha, rows_per_step=1, qp="active_set", domain=self.domain(),
                    params=p0, rollout=ExactClosedLoop(self.closed_loop, rtol=1e-8, atol=1e-9))
        opts.update(kw)
        return ImplicitFilter(self.system, self.safety_set(), self.backup, self.backup_set(), horizon, dt, **opts)
