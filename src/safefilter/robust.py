"""Robust backup-set filters: margins computed from a declared disturbance bound (issue #18; docs/robust.md).

The true plant is x' = f(x) + g(x) u + d with |d_i| <= w_i(x, u) (a declared
bound, ``DisturbanceBound``; ``parameter_bound`` derives one from parameter
intervals of a model). The filter keeps the nominal rollout of the backup law
and tightens its constraints (21) by a bound on how far the true backup flow
can drift from it:

* delta_k (n,): a componentwise bound on |psi_t(x0) - phi_t(x0)| at the
  constraint times, psi the disturbed and phi the nominal backup flow, from
  the variation-of-constants formula along phi with the remainder of the
  linearisation (``deviation``; a Volterra integral inequality solved by
  Picard iteration);
* r_k: a bound on |grad_x0 h_i(phi_t(x0)) d| = |grad h_i Q(t) d|, the
  disturbance's effect on the constraint's derivative (robust CBF term);

both taken as suprema over sampled initial states of the robust SBI they
define (a fixed point, ``robust_tightening``), and handed to ImplicitFilter
as a per-constraint-time ``tightening_profile`` and a shrunk backup set
(``robust_filter``). Everything sampled is multiplied by
``analysis.SAMPLED_SUP_FACTOR``: like the Theorem 1 margins, an engineering
margin over sampled suprema, not a proof.
"""

from __future__ import annotations

import itertools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._config import ensure_x64
from .analysis import SAMPLED_SUP_FACTOR, sample_set, sampled_map, sampled_max, theorem1_margins
from .flow import rollout
from .sets import Ellipsoid, Set, as_set
from .systems import ControlAffine

Array = jax.Array


class DisturbanceBound:
    """A declared bound |d_i| <= w_i on x' = f(x) + g(x) u + d.

    ``w(x)`` bounds d for any input in U (the filter's own step); ``w_backup(x)``
    (default: ``w``) bounds it under the backup law, u = u_b(x) (the backup
    rollout), which is smaller when the mismatch scales with the input.

    Args:
        w (array_like | Callable): Constant bound, shape ``(n,)``, >= 0; or ``w(x) -> (n,)`` in JAX.
        w_backup (Callable | None): ``w_b(x) -> (n,)`` under the backup law; default None: ``w``.
        how: How the bound was obtained (reported).
        jacobian (array_like | None): Elementwise bound (n, n) on |d d / d x| under the backup law (how fast the
            disturbance changes with the state); used by the contraction bound instead of w_b's Lipschitz
            constant. Default None (0 for a constant bound).

    Raises:
        ValueError: A constant bound that is negative or not finite.
    """

    def __init__(self, w, w_backup: Callable | None = None, how: str = "declared", jacobian=None):
        if callable(w):
            self.w = w
            self.constant = None
        else:
            c = np.asarray(w, dtype=np.float64)
            if c.ndim != 1 or not np.all(np.isfinite(c)) or np.any(c < 0):
                raise ValueError(f"a constant disturbance bound must be a finite (n,) array >= 0, got {w!r}")
            self.constant = c
            self.w = lambda x: jnp.asarray(c)
        self.w_backup = self.w if w_backup is None else w_backup
        self.how = how
        self.jacobian = None if jacobian is None else np.asarray(jacobian, float)

    def sup(self, safety: Set, domain=None, samples: int = 4096) -> np.ndarray:
        """The bound's sup over the safety set (exact for a constant bound, else sampled x factor)."""
        if self.constant is not None:
            return self.constant
        X = sample_set(safety, samples, domain=domain, seed=13)
        return SAMPLED_SUP_FACTOR * np.asarray(sampled_max(self.w, X))

    def __repr__(self):
        return f"DisturbanceBound({self.how})"


def parameter_bound(rhs: Callable, system: ControlAffine, lower, upper, backup: Callable | None = None, *,
                    interior: int = 3, safety: Set | None = None, domain=None,
                    samples: int = 4096) -> DisturbanceBound:
    """The bound w(x) = max over a parameter box of |rhs(x, u, theta) - f(x) - g(x) u|, u over U (or u_b(x)).

    ``rhs(x, u, theta)`` is the plant with parameter vector theta in [lower, upper]
    (the model f + g u at the nominal parameters). The deviation is affine in
    u, so its max over the input box U is at U's corners (exact). Over theta it is
    taken on the grid of ``interior`` points per parameter (corners included):
    exact wherever the deviation is monotone in each parameter (the pendulum's is
    affine), else a sampled max. ``backup``: the backup law, for ``w_backup``.

    Args:
        rhs: Plant ``(x (n,), u (m,), theta (k,)) -> (n,)`` in JAX.
        system: The nominal model (f, g, U).
        lower (array_like): Parameter lower bounds, shape ``(k,)``.
        upper (array_like): Parameter upper bounds, shape ``(k,)``.
        backup: Backup law for ``w_backup``; default None: ``w_backup`` = ``w``.
        interior: Grid points per parameter, >= 2 (2: corners only). Default 3.
        safety: With ``backup``: the set on which the disturbance's state sensitivity |d d/dx| is sampled
            (``DisturbanceBound.jacobian``). Default None: not computed.
        domain (tuple | None): Sampling box of ``safety``.
        samples: Candidate states for the sensitivity. Default 4096.

    Returns:
        DisturbanceBound with state-dependent ``w`` and ``w_backup``.

    Raises:
        ValueError: ``lower``/``upper`` of different shapes or ``lower > upper``; ``interior < 2``.
    """
    lo, hi = np.atleast_1d(np.asarray(lower, float)), np.atleast_1d(np.asarray(upper, float))
    if lo.shape != hi.shape or lo.ndim != 1 or np.any(lo > hi):
        raise ValueError(f"parameter box must be two (k,) arrays with lower <= upper, got {lower}, {upper}")
    if interior < 2:
        raise ValueError(f"interior must be >= 2 grid points per parameter, got {interior}")
    axes = [np.linspace(a, b, interior) for a, b in zip(lo, hi)]
    thetas = jnp.asarray(np.array(list(itertools.product(*axes))))
    corners = jnp.asarray(np.array(list(itertools.product(*zip(system.u_min, system.u_max)))))

    def dev(x, u):  # (T, n): |rhs_theta - f - g u| at every parameter grid point
        nominal = system.f(x) + system.g(x) @ u
        return jnp.abs(jax.vmap(lambda th: rhs(x, u, th))(thetas) - nominal)

    def w(x):
        return jnp.max(jax.vmap(lambda u: dev(x, u))(corners), axis=(0, 1))

    w_b = None if backup is None else (lambda x: jnp.max(dev(x, backup(x)), axis=0))
    jac = None
    if backup is not None and safety is not None:  # sup over states and parameters of |d/dx (rhs_th - f - g u_b)|
        def sens(x):
            def d_th(th):
                return jax.jacfwd(lambda z: rhs(z, backup(z), th) - system.f(z) - system.g(z) @ backup(z))(x)
            return jnp.max(jnp.abs(jax.vmap(d_th)(thetas)), axis=0)

        X = sample_set(safety, samples, domain=domain, seed=29)
        jac = SAMPLED_SUP_FACTOR * np.asarray(sampled_max(sens, X, chunk=256))
    exact = "exact" if interior == 2 else "grid"
    how = (f"max over the parameter box {lo.tolist()}..{hi.tolist()} ({interior}^{lo.size} grid, corners "
           f"included: {exact} where the deviation is monotone in each parameter) and over U's corners (exact: "
           "affine in u)")
    if jac is not None:
        how += f"; its state sensitivity sampled on {X.shape[0]} states x {SAMPLED_SUP_FACTOR}"
    return DisturbanceBound(w, w_b, how, jac)


def contraction_metric(system: ControlAffine, backup: Callable, bound: DisturbanceBound, x_eq,
                       starts: int = 4, seed: int = 0) -> tuple[np.ndarray, float]:
    """A weighted norm |e|_P in which the backup loop contracts fastest at x_eq, uncertainty included.

    Minimises max_j mu_P(J(x_eq) + dJ_j) over P (Nelder-Mead on a Cholesky factor, P_nn = 1),
    dJ_j the vertices of the disturbance's sensitivity box (``bound.jacobian``; none: J alone).

    Returns:
        ``(P, mu)``: the metric and its contraction rate at x_eq (negative: contracting).
    """
    import scipy.optimize

    n = system.n
    A = np.asarray(jax.jacfwd(system.closed_loop(backup))(jnp.asarray(x_eq, float)))
    As = A[None] if bound.jacobian is None else A[None] + np.asarray(_vertices(bound.jacobian))
    tril = np.tril_indices(n)

    def unpack(z):
        L = np.zeros((n, n))
        L[tril] = np.append(z, 0.0)
        L[np.diag_indices(n)] = np.exp(np.diag(L))
        return L @ L.T

    def mu(z):
        P = unpack(z)
        T = np.linalg.cholesky(P).T
        Ti = np.linalg.inv(T)
        return max(np.linalg.eigvalsh(_sym(T @ B @ Ti))[-1] for B in As)

    rng = np.random.default_rng(seed)
    m = tril[0].size - 1
    best = None
    for k in range(starts):
        z0 = np.zeros(m) if k == 0 else 0.5 * rng.standard_normal(m)
        r = scipy.optimize.minimize(mu, z0, method="Nelder-Mead", options={"maxiter": 400 * m, "xatol": 1e-6,
                                                                            "fatol": 1e-9})
        if best is None or r.fun < best.fun:
            best = r
    return unpack(best.x), float(best.fun)


class Deviation(NamedTuple):
    """Per-trajectory bounds along the nominal backup rollouts (constraint times k = 0..K)."""

    delta: np.ndarray  # (B, K + 1, n) componentwise bound on |psi_t - phi_t|
    drift: np.ndarray  # (B, K + 1, n) componentwise bound on |Q(t) d| for the current disturbance
    x: np.ndarray  # (B, K + 1, n) nominal states
    metric_bound: np.ndarray  # (B, K + 1) the contraction bound on |e|_P (before the min with the box bound)
    log_norm: np.ndarray  # (B, K + 1) mu_P along the rollout, uncertainty included
    constants: dict  # L_w, M (sampled x factor)


def _sym(A):
    return 0.5 * (A + A.T)


def _vertices(bound: np.ndarray) -> jnp.ndarray:
    """The vertices (V, n, n) of the matrix box |D_ij| <= bound_ij (only its nonzero entries vary)."""
    idx = np.argwhere(bound > 0)
    out = []
    for s in itertools.product((-1.0, 1.0), repeat=len(idx)):
        D = np.zeros_like(bound)
        D[idx[:, 0], idx[:, 1]] = np.asarray(s) * bound[idx[:, 0], idx[:, 1]]
        out.append(D)
    return jnp.asarray(np.array(out) if out else np.zeros((1,) + bound.shape))


def _constants(system: ControlAffine, backup, bound: DisturbanceBound, safety: Set, domain, samples: int = 4096):
    """L_w (Lipschitz of w_backup, 2-norm) and M_i (sup |Hess f_cl,i|_2), sampled x factor."""
    f_cl = system.closed_loop(backup)
    X = sample_set(safety, samples, domain=domain, seed=17)

    def fn(x):
        Jw = jax.jacfwd(bound.w_backup)(x)
        H = jax.hessian(f_cl)(x)  # (n, n, n)
        return jnp.linalg.norm(Jw, axis=1), jnp.linalg.norm(H, ord=2, axis=(1, 2))

    L_w, M = sampled_max(fn, X, chunk=256)
    return SAMPLED_SUP_FACTOR * np.asarray(L_w), SAMPLED_SUP_FACTOR * np.asarray(M)


def deviation(system: ControlAffine, backup: Callable, bound: DisturbanceBound, X0, horizon: float, dt: float,
              *, safety: Set, domain=None, picard: int = 30, chunk: int = 16, coarse: int = 100,
              metric=None) -> Deviation:
    """Bounds on the true backup flow's deviation from the nominal rollout, for each initial state in X0.

    e = psi_t - phi_t solves e' = J(phi_t) e + d + R with |d| <= w_b(phi_t) + L_w |e| and
    |R_i| <= M_i |e|^2 / 2 (Taylor), so by variation of constants
    |e(t)| <= int_0^t |Phi(t, s)| (w_b(phi_s) + L_w |e(s)| + M |e(s)|^2 / 2) ds, Phi the transition
    matrix of the linearisation (Q of (19)). The smallest solution of that Volterra inequality is
    reached by Picard iteration from 0 (``picard`` rounds, upper Riemann sums on the dt grid); a
    trajectory whose iteration does not settle gets inf. drift_k = |Q(t_k)| w(x0): the bound on
    |Q(t_k) d| for the disturbance at x0 (any input in U).

    Args:
        system: The nominal model.
        backup: Backup law u_b.
        bound: The declared disturbance bound.
        X0 (array_like): Initial states, shape ``(B, n)``.
        horizon: Horizon T, in seconds.
        dt: Constraint-time spacing (and quadrature step), in seconds.
        safety: The safety set (sampled for L_w, M).
        domain (tuple | None): Sampling box of the safety set.
        picard: Picard rounds. Default 30.
        chunk: Initial states per compiled batch. Default 16.
        metric (np.ndarray | None): P of the weighted norm |e|_P = sqrt(e' P e) of the contraction bound
            (e.g. the backup set's Lyapunov matrix); default None: the identity.
        coarse: About this many quadrature intervals over the horizon (every K / coarse constraint times,
            when that divides K; else every one). Default 100.

    Returns:
        Deviation with ``delta`` and ``drift`` of shape ``(B, K + 1, n)``.
    """
    ensure_x64()
    f_cl = system.closed_loop(backup)
    n = system.n
    K = int(round(horizon / dt))
    c = max(1, K // coarse) if K % max(1, K // coarse) == 0 else 1  # quadrature every c constraint times
    Kc = K // c
    L_w, M = _constants(system, backup, bound, safety, domain)
    Lw, Mh = jnp.asarray(L_w), jnp.asarray(M) / 2.0
    tri = jnp.asarray(np.tril(np.ones((Kc + 1, Kc + 1)), -1))  # s < t
    Pm = np.eye(n) if metric is None else np.asarray(metric, float)
    Lc = np.linalg.cholesky(Pm)  # P = L L^T: |e|_P = |L^T e|_2
    Tm, Tmi = jnp.asarray(Lc.T), jnp.asarray(np.linalg.inv(Lc.T))
    lam_min = float(np.linalg.eigvalsh(Pm)[0])
    absP = jnp.asarray(np.abs(Pm))
    ball_box = jnp.asarray(np.sqrt(np.diag(np.linalg.inv(Pm))))  # the P-ball of radius 1 lies in |e_i| <= this

    def box_norm(v):  # sup of |e|_P over |e_i| <= v_i (<= sqrt(v' |P| v))
        return jnp.sqrt(jnp.maximum(v @ absP @ v, 0.0))

    if bound.constant is not None:
        lwP, dJ = 0.0, None  # a constant bound does not change with the state
    elif bound.jacobian is not None:
        lwP, dJ = 0.0, _vertices(bound.jacobian)  # d(y) - d(x) = (mean of dd/dx) e: a polytope of matrices
    else:
        lwP, dJ = float(np.sqrt(L_w @ np.abs(Pm) @ L_w) / np.sqrt(lam_min)), None  # |w_b(y) - w_b(x)|_P per |e|_P

    def log_norm(x):  # max over the polytope's vertices of mu_P(J(x) + dJ_j) (mu_P is convex in the matrix)
        A = jax.jacfwd(f_cl)(x)
        As = A[None] if dJ is None else A[None] + dJ
        return jnp.max(jax.vmap(lambda B: jnp.max(jnp.linalg.eigvalsh(_sym(Tm @ B @ Tmi))))(As))
    corners01 = jnp.asarray(np.array(list(itertools.product((0.0, 1.0), repeat=n))))

    def one(x0):
        xs_all, Q_all = rollout(f_cl, x0, jnp.eye(n), dt, K, "rk4")  # Q(t_k) = Phi(t_k, 0)
        xs, Q = xs_all[::c], Q_all[::c]
        Qi = jnp.linalg.inv(Q)
        Phi = jnp.abs(jnp.einsum("tij,sjk->tsik", Q, Qi))  # |Phi(t, s)| at the quadrature points
        Phi = jnp.maximum(Phi, jnp.concatenate([Phi[:, 1:], Phi[:, -1:]], 1))  # the larger end of [s_j, s_j+1]
        kern = Phi * tri[:, :, None, None] * (c * dt)
        # w_b over each quadrature interval: the largest at its fine constraint times
        wb_all = jax.vmap(bound.w_backup)(xs_all)  # (K+1, n)
        wb = jnp.max(jnp.concatenate([wb_all[:-1].reshape(Kc, c, n), wb_all[1:].reshape(Kc, c, n)], 1), axis=1)
        wb = jnp.concatenate([wb, wb[-1:]], 0)  # (Kc+1, n): interval [t_j, t_j+1] at j

        def up(g):  # upper Riemann sum: the larger of the interval's two ends
            return jnp.maximum(g, jnp.concatenate([g[1:], g[-1:]], 0))

        def step(e, _):
            ne = up(jnp.linalg.norm(e, axis=1)[:, None])
            g = wb + Lw[None] * ne + Mh[None] * ne ** 2
            return jnp.einsum("tsik,sk->ti", kern, g), None

        e, _ = jax.lax.scan(step, jnp.zeros((Kc + 1, n)), None, length=picard)
        e_next = step(e, None)[0]
        settled = jnp.all(jnp.isfinite(e)) & jnp.all(e_next <= e * (1 + 1e-6) + 1e-12)
        e_next = jnp.where(settled, e_next, jnp.inf)
        # The metric bound D >= |e|_P (log-norm comparison), restarted from the box bound wherever smaller.
        mus = jax.vmap(log_norm)(xs)
        mu = jnp.maximum(mus, jnp.concatenate([mus[1:], mus[-1:]]))  # the larger end of each interval
        wP = jax.vmap(box_norm)(wb)
        hq = c * dt
        # the Hessian over the box x_t +- e (where the true state lies): sampled at its corners and centre
        box = jnp.where(jnp.isfinite(e_next), e_next, 0.0)
        box = jnp.maximum(box, jnp.concatenate([box[1:], box[-1:]], 0))
        xb = jnp.maximum(xs, jnp.concatenate([xs[1:], xs[-1:]], 0))  # interval ends: centre the box on both
        xa = jnp.minimum(xs, jnp.concatenate([xs[1:], xs[-1:]], 0))
        lo_b, hi_b = xa - box, xb + box

        def hess_box(lo, hi):
            pts = jnp.concatenate([0.5 * (lo + hi)[None], lo[None] + (hi - lo)[None] * corners01], 0)
            Hs = jax.vmap(jax.hessian(f_cl))(pts)  # (C, n, n, n)
            return SAMPLED_SUP_FACTOR * jnp.max(jnp.linalg.norm(Hs, ord=2, axis=(2, 3)), axis=0)

        Mloc = jnp.where(jnp.all(jnp.isfinite(e_next)), jax.vmap(hess_box)(lo_b, hi_b), jnp.asarray(M)[None])
        mhPs = jax.vmap(lambda m: jnp.sqrt((m / 2) @ absP @ (m / 2)) / lam_min)(Mloc)

        def metric_step(D, j):
            a = mu[j] + lwP + mhPs[j] * D
            D1 = jnp.where(jnp.abs(a) > 1e-12, D * jnp.exp(a * hq) + wP[j] * jnp.expm1(a * hq) / a, D + wP[j] * hq)
            D1 = jnp.where(jnp.isfinite(D1) & (D1 >= 0), D1, jnp.inf)
            D1 = jnp.minimum(D1, box_norm(e_next[j + 1]))
            return D1, D1

        _, Ds = jax.lax.scan(metric_step, jnp.float64(0.0), jnp.arange(Kc))
        Ds = jnp.concatenate([jnp.zeros(1), Ds])
        e_next = jnp.minimum(e_next, Ds[:, None] * ball_box[None])
        # back to every constraint time: the larger of the enclosing quadrature points (e grows between them
        # at most to the next one's value up to quadrature error)
        j = jnp.arange(K + 1) // c
        e_fine = jnp.maximum(e_next[j], e_next[jnp.minimum(j + 1, Kc)])
        drift = jnp.einsum("tij,j->ti", jnp.abs(Q_all), bound.w(x0))
        return e_fine, drift, xs_all, Ds[j], mu[j]

    X0 = np.asarray(X0, float)
    D, R, Xs, Dm, mus = (np.asarray(a) for a in sampled_map(one, X0, chunk=chunk))
    return Deviation(D, R, Xs, Dm, mus, {"L_w": L_w, "M": M, "metric": Pm})


def parameter_deviation(rhs: Callable, system: ControlAffine, backup: Callable, bound: DisturbanceBound, lower,
                        upper, X0, horizon: float, dt: float, *, interior: int = 3, chunk: int = 64) -> Deviation:
    """Sampled deviation of the true backup flow for *constant* parameters theta in [lower, upper].

    delta_k = SAMPLED_SUP_FACTOR x max over the parameter grid (``interior`` points per parameter,
    corners included) of |psi^theta_{t_k}(x0) - phi_{t_k}(x0)|, psi^theta the plant's backup flow
    (RK4 at dt, as the nominal rollout). Sound for parameters that are constant over the horizon and
    a worst case on the grid (e.g. monotone in each parameter); time-varying disturbances need
    ``deviation``. drift_k = |Q(t_k)| w(x0) as there.

    Args:
        rhs: Plant ``(x, u, theta) -> (n,)``.
        system: The nominal model.
        backup: Backup law u_b.
        bound: The declared bound (for the drift term; usually ``parameter_bound`` of the same box).
        lower (array_like): Parameter lower bounds ``(k,)``.
        upper (array_like): Parameter upper bounds ``(k,)``.
        X0 (array_like): Initial states ``(B, n)``.
        horizon: Horizon T, in seconds.
        dt: Constraint-time spacing, in seconds.
        interior: Grid points per parameter (>= 2). Default 3.
        chunk: Initial states per compiled batch. Default 64.

    Returns:
        Deviation (``metric_bound`` and ``log_norm`` NaN).
    """
    ensure_x64()
    lo, hi = np.atleast_1d(np.asarray(lower, float)), np.atleast_1d(np.asarray(upper, float))
    thetas = jnp.asarray(np.array(list(itertools.product(*[np.linspace(a, b, interior) for a, b in zip(lo, hi)]))))
    f_cl = system.closed_loop(backup)
    n, K = system.n, int(round(horizon / dt))
    from .flow import integrate

    def one(x0):
        xs = integrate(f_cl, x0, dt, K, "rk4")
        _, Q = rollout(f_cl, x0, jnp.eye(n), dt, K, "rk4")
        ys = jax.vmap(lambda th: integrate(lambda y: rhs(y, backup(y), th), x0, dt, K, "rk4"))(thetas)
        e = SAMPLED_SUP_FACTOR * jnp.max(jnp.abs(ys - xs[None]), axis=0)
        e = jnp.where(jnp.isfinite(e), e, jnp.inf)
        return e, jnp.einsum("tij,j->ti", jnp.abs(Q), bound.w(x0)), xs

    D, R, Xs = (np.asarray(a) for a in sampled_map(one, np.asarray(X0, float), chunk=chunk))
    nan = np.full(D.shape[:2], np.nan)
    return Deviation(D, R, Xs, nan, nan, {"L_w": np.full(n, np.nan), "M": np.full(n, np.nan),
                                          "parameter_grid": thetas.shape[0]})


class RobustTightening(NamedTuple):
    """What robust_filter hands to ImplicitFilter, and how it was found."""

    profile: np.ndarray  # (K + 1, N_s) extra eps of (21b) per constraint time (deviation + drift / alpha)
    eps_b: float  # reduction of the backup set's level (terminal deviation + drift / alpha_b)
    backup_set: Ellipsoid  # the shrunk backup set the filter uses
    delta: np.ndarray  # (K + 1, n) sup over the robust SBI's samples of the deviation bound
    drift: np.ndarray  # (K + 1, n) sup of |Q(t) d|
    members: int  # sampled initial states in the robust SBI
    nominal_members: int  # ... in the nominal SBI
    samples: int
    iterations: int
    constants: dict
    how: str

    def __str__(self):
        return (f"robust tightening ({self.how}): max profile {np.max(self.profile):.4g}, eps_b {self.eps_b:.4g}, "
                f"robust SBI {self.members}/{self.samples} samples (nominal {self.nominal_members}), "
                f"{self.iterations} fixed-point rounds, L_w {np.round(self.constants['L_w'], 4).tolist()}, "
                f"M {np.round(self.constants['M'], 4).tolist()}")


def _abs_jacobian(safety: Set, domain, samples: int = 4096) -> np.ndarray:
    """(N_s, n) sup over the set of |d h_i / d x_j|: exact for an affine set, else sampled x factor."""
    aff = safety.affine()
    if aff is not None and not safety.parametric:
        return np.abs(aff[0])
    X = sample_set(safety, samples, domain=domain, seed=19)
    return SAMPLED_SUP_FACTOR * np.asarray(sampled_max(lambda x: jnp.abs(safety.jacobian(x)), X))


def check_robust_invariance(system: ControlAffine, backup: Callable, bound: DisturbanceBound, bset: Ellipsoid,
                            samples: int = 2048, seed: int = 23) -> float:
    """max over sampled boundary points of S_b of dV/dt + 2 |P (x - c)| . w_b(x), V = (x-c)' P (x-c).

    <= 0 means S_b is (as far as sampling shows) robustly invariant under u_b for every |d| <= w_b.
    """
    rng = np.random.default_rng(seed)
    Z = rng.standard_normal((samples, system.n))
    Z /= np.linalg.norm(Z, axis=1, keepdims=True)
    L = np.linalg.cholesky(np.linalg.inv(bset.P))
    X = bset.center + np.sqrt(bset.level) * Z @ L.T  # on V = level
    f_cl = system.closed_loop(backup)
    P, c = jnp.asarray(bset.P), jnp.asarray(bset.center)

    def vdot(x):
        gx = 2.0 * P @ (x - c)
        return gx @ f_cl(x) + jnp.abs(gx) @ bound.w_backup(x)

    return float(np.max(sampled_map(vdot, X)))


def _vertex_vdot(system: ControlAffine, backup: Callable, rollout, bset: Ellipsoid) -> Callable:
    """Compiled X (B, n) -> (B,) max over the vertex fields f_j of 2 (x - c)' P f_j(x)."""
    P, c = jnp.asarray(bset.P), jnp.asarray(bset.center)
    fields = vertex_fields(system, backup, rollout)

    def one(x):
        return jnp.max(jnp.stack([2.0 * (x - c) @ P @ f(x) for f in fields]))

    return jax.jit(jax.vmap(one))


def _boundary(bset: Ellipsoid, samples: int, seed: int) -> np.ndarray:
    """``samples`` random points on the boundary of the ellipsoid."""
    rng = np.random.default_rng(seed)
    Z = rng.standard_normal((samples, bset.n))
    Z /= np.linalg.norm(Z, axis=1, keepdims=True)
    return bset.center + np.sqrt(bset.level) * Z @ np.linalg.cholesky(np.linalg.inv(bset.P)).T


def check_vertex_invariance(system: ControlAffine, backup: Callable, rollout, bset: Ellipsoid,
                            samples: int = 2048, seed: int = 23, _vdot: Callable | None = None) -> float:
    """max over sampled boundary points of S_b and the vertex fields f_j of dV/dt = 2 (x - c)' P f_j(x)."""
    vdot = _vertex_vdot(system, backup, rollout, bset) if _vdot is None else _vdot
    return float(np.max(np.asarray(vdot(jnp.asarray(_boundary(bset, samples, seed))))))


def robust_backup_set(system: ControlAffine, backup: Callable, bound: DisturbanceBound | None, bset: Ellipsoid,
                      shrink: float = 0.95, tries: int = 60, rollout=None) -> Ellipsoid:
    """The largest level c * shrink^j (j = 0, 1, ...) at which S_b passes check_robust_invariance (for any
    |d| <= w_b), or with ``rollout`` (DisturbanceVertices, and ``bound`` None) check_vertex_invariance (every
    vertex field points inwards on the boundary).

    Raises:
        ValueError: No level of the ``tries`` tried is robustly invariant.
    """
    level = bset.level
    vdot = None if rollout is None else _vertex_vdot(system, backup, rollout, bset)  # P and c fixed: compile once
    for _ in range(tries):
        cand = Ellipsoid(bset.P, level, bset.center)
        worst = (check_vertex_invariance(system, backup, rollout, cand, _vdot=vdot) if rollout is not None
                 else check_robust_invariance(system, backup, bound, cand))
        if worst <= 0:
            return cand
        level *= shrink
    raise ValueError(f"no level of the backup set down to {level:.3g} is robustly invariant under the declared "
                     "bound (on sampled boundary points)")


def robust_tightening(system: ControlAffine, safety: Set, backup: Callable, backup_set: Ellipsoid,
                      bound: DisturbanceBound, horizon: float, dt: float, *, alpha: float = 1.0,
                      alpha_b: float | None = None, epsilon=None, domain=None, samples: int = 4000,
                      rounds: int = 10, seed: int = 0, picard: int = 30, metric=None,
                      parameters: tuple | None = None) -> RobustTightening:
    """The tightening of (21) that covers every disturbance within ``bound``, from sampled robust-SBI states.

    Constraint time t_k, component i: the filter enforces (21b) with eps_i + profile_ki,
    profile_ki = |grad h_i| . max(delta_k, delta_k+1) + |grad h_i| . drift_k / alpha, and (21a) on
    S_b shrunk by eps_b (terminal deviation and drift). delta and drift are suprema over the
    sampled initial states of the robust SBI (the states meeting these tightened constraints
    along their nominal rollout), found as a fixed point: start from the nominal SBI, recompute
    the suprema over the members, recompute the members, until the suprema over the members no
    longer exceed the tightening that defined them (``rounds`` at most).

    Args:
        system: The nominal model.
        safety: Safety set S.
        backup: Backup law u_b.
        backup_set: Backup set S_b, an Ellipsoid; its level is first reduced to the largest robustly
            invariant one (robust_backup_set).
        bound: The declared disturbance bound.
        horizon: Horizon T, in seconds.
        dt: Constraint-time spacing, in seconds (the filter's dt with stride 1).
        alpha: The filter's linear class-K gain of (21b) (the drift term is folded into eps by it).
        alpha_b: The gain of (21a); default None: ``alpha``.
        epsilon (np.ndarray | None): The filter's Theorem 1 eps (N_s,) for the membership test; default None:
            theorem1_margins at eta = dt.
        domain (tuple | None): Sampling box of the safety set.
        samples: Candidate initial states drawn in the safety set. Default 4000.
        rounds: Candidate tightenings tried: 4 x rounds quantiles of the states' own needs. Default 10.
        seed: Random seed. Default 0.
        picard: Picard rounds of ``deviation``. Default 30.
        metric (np.ndarray | None): P of the contraction bound; default None: ``contraction_metric`` at the
            backup set's centre.
        parameters (tuple | None): ``(rhs, lower, upper)``: constant parameter mismatch; the deviation then comes
            from plant rollouts on the parameter grid (parameter_deviation) instead of the bound for any
            time-varying |d| <= w. Default None.

    Returns:
        RobustTightening.

    Raises:
        ValueError: The backup set is not an Ellipsoid, has no robustly invariant level,
            the robust SBI has no sampled member, or the gains are not positive numbers.
    """
    ensure_x64()
    safety = as_set(safety, system.n)
    if not isinstance(backup_set, Ellipsoid):
        raise ValueError("robust_tightening needs an Ellipsoid backup set (its level is reduced by eps_b)")
    alpha_b = alpha if alpha_b is None else alpha_b
    for name, a in (("alpha", alpha), ("alpha_b", alpha_b)):
        if callable(a) or not np.isfinite(a) or a <= 0:
            raise ValueError(f"the robust tightening folds the drift term into eps by a linear class-K gain: "
                             f"{name} must be a positive number, got {a!r}")
    backup_set = robust_backup_set(system, backup, bound, backup_set)  # its largest robustly invariant level
    if epsilon is None:
        epsilon = theorem1_margins(system, safety, backup, dt, domain=domain).eps
    eps = np.asarray(epsilon, float)
    X0 = sample_set(safety, samples, domain=domain, seed=seed)
    if parameters is not None:  # constant parameters: sampled rollouts of the plant over the parameter grid
        rhs, p_lo, p_hi = parameters
        dev = parameter_deviation(rhs, system, backup, bound, p_lo, p_hi, X0, horizon, dt)
        how = f"{bound.how}; deviation from plant rollouts on the parameter grid (constant parameters), sampled"
    else:
        if metric is None:
            metric, _ = contraction_metric(system, backup, bound, backup_set.center)
        dev = deviation(system, backup, bound, X0, horizon, dt, safety=safety, domain=domain, picard=picard,
                        metric=metric)
        how = f"{bound.how}; deviation bound for any |d| <= w (variation of constants + contraction)"
    G = _abs_jacobian(safety, domain)  # (N_s, n)
    H = np.asarray(sampled_map(lambda X: jax.vmap(safety.h)(X), dev.x))  # (B, K+1, N_s)
    P, c, lev = backup_set.P, backup_set.center, backup_set.level
    xT = dev.x[:, -1] - c
    hb = lev - np.einsum("bi,ij,bj->b", xT, P, xT)
    grad_b = np.abs(2.0 * xT @ P)  # (B, n): |grad h_b(x_T)|

    fin = np.all(np.isfinite(dev.delta), axis=(1, 2))  # unsettled bounds: never members
    delta = np.where(fin[:, None, None], dev.delta, 0.0)
    env = np.maximum(delta, np.concatenate([delta[:, 1:], delta[:, -1:]], 1))  # covers [t_k, t_k+1]
    own = env @ G.T + (dev.drift @ G.T) / alpha  # (B, K+1, N_s): each trajectory's own profile
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=system.n)))
    V = signs[None] * delta[:, -1][:, None]  # (B, 2^n, n)
    own_b = (2.0 * np.sqrt(lev) * np.sqrt(np.max(np.einsum("bsi,ij,bsj->bs", V, P, V), axis=1))
             + np.einsum("bi,ij,bj->b", delta[:, -1], np.abs(P), delta[:, -1])
             + np.sum(grad_b * dev.drift[:, -1], axis=1) / alpha_b)  # sup over S_b and |e| <= delta_T of h_b(x) - h_b(x + e), + drift
    own_b = np.where(fin, own_b, np.inf)
    size = np.where(fin, np.maximum(np.max(own, axis=(1, 2)), own_b), np.inf)

    def member(prof, eps_b):
        return fin & np.all(H - eps[None, None] - prof[None] >= 0, axis=(1, 2)) & (hb - eps_b >= 0)

    nominal = np.all(H - eps[None, None] >= 0, axis=(1, 2)) & (hb >= 0)
    start = nominal & fin & (hb - own_b >= 0) & np.all(H - eps - own >= 0, axis=(1, 2))  # each meets its own
    if not start.any():
        raise ValueError("the robust SBI is empty on the samples: no sampled state meets even its own tightening "
                         "(the declared bound is too large for this backup law and horizon)")
    # Candidate tightenings: T1 = the suprema over the self-consistent states of size <= tau, then
    # T2 = max(T1, the suprema over the states T1 admits). T2 admits a subset of those, so every state it
    # admits has its own bounds inside T2 (consistent). The candidate admitting the most states wins.
    best, it = None, 0
    for tau in np.unique(np.quantile(size[start], np.linspace(0.05, 1.0, 4 * rounds))):
        it += 1
        M = start & (size <= tau)
        prof, eps_b = np.max(own[M], axis=0), float(np.max(own_b[M]))
        R = member(prof, eps_b)
        if not R.any():
            continue
        prof, eps_b = np.maximum(prof, np.max(own[R], axis=0)), max(eps_b, float(np.max(own_b[R])))
        R = member(prof, eps_b)
        if R.any() and (best is None or R.sum() > best[2].sum()):
            best = (prof, eps_b, R)
    if best is None:
        raise ValueError("the robust SBI is empty on the samples: no candidate tightening admits a sampled state")
    prof, eps_b, R = best
    d, r = np.max(delta[R], axis=0), np.max(dev.drift[R], axis=0)
    if eps_b >= lev:
        raise ValueError(f"the terminal tightening {eps_b:.4g} swallows the backup set (level {lev:.4g})")
    shrunk = Ellipsoid(P, lev - eps_b, c)
    return RobustTightening(prof, float(eps_b), shrunk, d, r, int(R.sum()), int(nominal.sum()),
                            X0.shape[0], it, dev.constants, how)


def tightened_filter(system: ControlAffine, safety: Set, backup: Callable, backup_set: Ellipsoid,
                  bound: DisturbanceBound, horizon: float, dt: float, *, alpha: float = 1.0, samples: int = 4000,
                  domain=None, **filter_kw):
    """ImplicitFilter with (21) tightened along the trajectory for any |d| <= w (robust_tightening; ``filt.robust``).

    Args:
        system: The nominal model.
        safety: Safety set S.
        backup: Backup law u_b.
        backup_set: Ellipsoid backup set, robustly invariant under u_b.
        bound: The declared disturbance bound.
        horizon: Horizon T, in seconds.
        dt: Rollout step, in seconds (constraint times every dt).
        alpha: Linear class-K gain (positive number). Default 1.0.
        samples: Candidate initial states of the fixed point. Default 4000.
        domain (tuple | None): Sampling box of the safety set.
        **filter_kw (Any): Further ImplicitFilter arguments (not ``stride``, ``tightening_profile``).

    Returns:
        (ImplicitFilter): The filter, with ``.robust`` the RobustTightening.
    """
    from .filters import ImplicitFilter

    for k in ("stride", "tightening_profile", "alpha_b"):
        if k in filter_kw:
            raise ValueError(f"robust_filter sets {k} itself")
    nominal = ImplicitFilter(system, safety, backup, backup_set, horizon, dt, alpha=alpha, domain=domain,
                             check_backup_set=False, **filter_kw)
    tight = robust_tightening(system, nominal.safety, backup, backup_set, bound, horizon, dt, alpha=alpha,
                              epsilon=nominal.epsilon, domain=domain, samples=samples)
    filt = ImplicitFilter(system, safety, backup, tight.backup_set, horizon, dt, alpha=alpha,
                          domain=domain, tightening_profile=tight.profile, **filter_kw)
    filt.robust = tight
    return filt


class RobustReport(NamedTuple):
    """How a robust_filter was built (``filt.robust``)."""

    bound: str  # how the disturbance bound was obtained
    rollout: str  # the vertex rollout
    nominal_level: float  # the backup set's level before
    level: float  # ... and its robustly invariant level used

    def __str__(self):
        return (f"robust filter: {self.rollout}; backup set level {self.nominal_level:.4g} -> {self.level:.4g} "
                f"(robustly invariant for {self.bound})")


def _robust_backup(system: ControlAffine, backup: Callable, backup_set: Ellipsoid, rollout) -> Ellipsoid:
    """The backup set at the largest level robustly invariant for every vertex field of ``rollout``."""
    from .rollouts import DisturbanceVertices

    if not isinstance(rollout, DisturbanceVertices):
        raise TypeError("a robust filter needs rollout=DisturbanceVertices (parameter_vertices or additive_vertices)")
    return robust_backup_set(system, backup, None, backup_set, rollout=rollout)


def robust_filter(system: ControlAffine, safety: Set, backup: Callable, backup_set: Ellipsoid,
                  bound: DisturbanceBound, horizon: float, dt: float, *, rollout, **filter_kw):
    """ImplicitFilter robust to a declared bound: vertex rollouts plus a robustly invariant backup set.

    (21) must hold along the backup flow of every vertex field of ``rollout`` (parameter_vertices or
    additive_vertices), each with its own Theorem 1 margin; the backup set's level is reduced to the
    largest at which every vertex field points into it on its boundary (robust_backup_set with the
    vertices; the construction check then rolls every vertex out from S_b).
    No margin is tuned: everything comes from the declared bound. ``filt.robust`` is a RobustReport.

    Args:
        system: The nominal model.
        safety: Safety set S.
        backup: Backup law u_b.
        backup_set: Ellipsoid backup set.
        bound: The declared disturbance bound (reported; the vertices come from the same declaration).
        horizon: Horizon T, in seconds.
        dt: Rollout step, in seconds.
        rollout (DisturbanceVertices): Vertex rollout from the same declared bound.
        **filter_kw (Any): Further ImplicitFilter arguments.

    Returns:
        (ImplicitFilter): The filter, with ``.robust`` a RobustReport.
    """
    from .filters import ImplicitFilter

    return _with_robust_backup(ImplicitFilter, system, safety, backup, backup_set, bound, horizon, dt, rollout,
                               filter_kw)


def _with_robust_backup(cls, system, safety, backup, backup_set, bound, horizon, dt, rollout, filter_kw):
    """``cls`` (a filter) on the robustly invariant backup set of ``rollout``'s vertices, with ``.robust``."""
    bset = _robust_backup(system, backup, backup_set, rollout)
    filt = cls(system, safety, backup, bset, horizon, dt, rollout=rollout, **filter_kw)
    filt.robust = RobustReport(bound.how, repr(rollout), backup_set.level, bset.level)
    return filt


def robust_blending_filter(system: ControlAffine, safety: Set, backup: Callable, backup_set: Ellipsoid,
                           bound: DisturbanceBound, horizon: float, dt: float, *, rollout, **filter_kw):
    """BlendingFilter (Sec. VI) robust to a declared bound, from the same vertices as ``robust_filter``.

    h(x) is the least over the vertex fields of ``rollout`` of the normalised SBI value (14), (17), each
    along its own backup flow and ending in the backup set at the largest level every vertex field
    points into (as robust_filter); u = u_b(x) wherever that h <= 0 (Prop. 8). Guarantee for a plant
    equal to one vertex field j: inside the robust SBI (every vertex's value > 0) the state is in
    vertex j's own SBI, and outside it the output is u_b, under which j's SBI is forward invariant, so
    the state never leaves j's SBI, which lies in S (docs/robust.md). Nothing is tuned.

    Args:
        system: The nominal model.
        safety: Safety set S.
        backup: Backup law u_b.
        backup_set: Ellipsoid backup set.
        bound: The declared disturbance bound (reported; the vertices come from the same declaration).
        horizon: Horizon T, in seconds.
        dt: Rollout step, in seconds.
        rollout (DisturbanceVertices): Vertex rollout from the same declared bound.
        **filter_kw (Any): Further BlendingFilter arguments (switching, scale, scale_b, ...).

    Returns:
        (BlendingFilter): The filter, with ``.robust`` a RobustReport.
    """
    from .filters import BlendingFilter

    return _with_robust_backup(BlendingFilter, system, safety, backup, backup_set, bound, horizon, dt, rollout,
                               filter_kw)


# ----------------------------------------------------------------------------- vertex rollouts


def parameter_vertices(rhs: Callable, system: ControlAffine, backup: Callable, lower, upper):
    """DisturbanceVertices whose vertex fields are the plant's backup closed loop at each corner of a parameter box.

    Vertex j: x' = f_cl(x) + F(x, theta_j) with F(x, theta) = rhs(x, u_b(x), theta) - f_cl(x) (a
    rollouts.VertexTerm, the vertices are the corners theta_j themselves), i.e. exactly the plant at corner
    theta_j under the backup law; each vertex evaluates only its own corner's plant (the earlier form
    f_cl + E(x) e_j, E's V columns all corners' differences, evaluated all V plants at every vertex:
    V^2 plant evaluations per field evaluation instead of V, benchmarks/robust_segway_speed.py). The filter then needs
    (21) along every corner's backup flow (rollouts.over_vertices), with the Theorem 1 margins and the
    backup-set checks at every corner (problem.BackupProblem). Sound for constant parameters where the
    corners are the worst case (monotone dependence; check_vertex_worst_case samples that).

    Args:
        rhs: Plant ``(x, u, theta) -> (n,)`` in JAX.
        system: The nominal model.
        backup: Backup law u_b.
        lower (array_like): Parameter lower bounds ``(k,)``.
        upper (array_like): Parameter upper bounds ``(k,)``.

    Returns:
        (DisturbanceVertices): 2^k vertex fields.
    """
    from .rollouts import DisturbanceVertices

    lo, hi = np.atleast_1d(np.asarray(lower, float)), np.atleast_1d(np.asarray(upper, float))
    if lo.shape != hi.shape or lo.ndim != 1 or np.any(lo > hi):
        raise ValueError(f"parameter box must be two (k,) arrays with lower <= upper, got {lower}, {upper}")
    thetas = np.array(list(itertools.product(*zip(lo, hi))))
    f_cl = system.closed_loop(backup)

    def corner_minus_model(x, theta):  # F(x, theta_j): one plant evaluation per vertex under the vmap
        return rhs(x, backup(x), theta) - f_cl(x)

    return DisturbanceVertices(thetas, term=corner_minus_model)


def additive_vertices(w):
    """DisturbanceVertices at the 2^k corners of the box |d_i| <= w_i (only the nonzero w_i vary).

    Args:
        w (array_like): Bound, shape ``(n,)``, >= 0, at least one positive.

    Returns:
        (DisturbanceVertices): The box's corners as vertices.
    """
    from .rollouts import DisturbanceVertices

    w = np.asarray(w, float)
    if w.ndim != 1 or not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
        raise ValueError(f"w must be a finite (n,) array >= 0 with a positive entry, got {w!r}")
    idx = np.nonzero(w > 0)[0]
    out = []
    for s in itertools.product((-1.0, 1.0), repeat=idx.size):
        d = np.zeros_like(w)
        d[idx] = np.asarray(s) * w[idx]
        out.append(d)
    return DisturbanceVertices(np.array(out))


def declared(rhs: Callable, system: ControlAffine, backup: Callable, n_params: int, channels,
             mismatch: float = 0.0, disturbance: float = 0.0):
    """(bound, rollout) for one declared uncertainty: +-``mismatch`` (a fraction) on every one of the
    model's ``n_params`` parameters, or |d| <= ``disturbance`` on the state coordinates ``channels``.

    Args:
        rhs: The plant model ``rhs(x, u, theta)``, theta = 1 nominal (parameter_bound).
        system: The nominal system.
        backup: The backup law.
        n_params: Number of scaled parameters.
        channels (Sequence[int]): State coordinates the additive disturbance acts on.
        mismatch: Relative parameter mismatch, > 0 to declare it. Default 0.0.
        disturbance: Additive bound, > 0 to declare it. Default 0.0.

    Returns:
        (tuple): The pair (DisturbanceBound, DisturbanceVertices) of the declared uncertainty.

    Raises:
        ValueError: Both or neither declared.
    """
    if mismatch > 0 and disturbance > 0:
        raise ValueError("declare either a parameter mismatch or an additive disturbance bound, not both (yet)")
    if mismatch > 0:
        lo, hi = np.full(n_params, 1.0 - mismatch), np.full(n_params, 1.0 + mismatch)
        bound = parameter_bound(rhs, system, lo, hi, backup=backup, interior=2)
        return bound, parameter_vertices(rhs, system, backup, lo, hi)
    if disturbance > 0:
        w = np.zeros(system.n)
        w[list(channels)] = disturbance
        return DisturbanceBound(w, how=f"declared |d| <= {w.tolist()}"), additive_vertices(w)
    raise ValueError("the robust filter needs a declared bound: mismatch > 0 or disturbance > 0")


def vertex_fields(system: ControlAffine, backup: Callable, rollout) -> list[Callable]:
    """The closed-loop fields f_cl + E d_j (or f_cl + d_j) of a DisturbanceVertices rollout, one per vertex."""
    from .rollouts import _push

    f_cl = system.closed_loop(backup)
    return [(lambda x, d=jnp.asarray(d): f_cl(x) + _push(rollout.matrix, x, d)) for d in rollout.vertices]


class RobustSBI:
    """The robust SBI on a batch of states: the least over the vertex fields of the SBI value (17), (14).

    ``value(x) = min_j min(h_{S_T}^j(x) - max eps, h_b(phi^j_T(x)))`` (eps: the filter's tightening, one
    number), >= 0 on the robust SBI. Compiled once; call on grids of shape (..., n).

    Args:
        system: The nominal model.
        safety (Set | Callable): Safety set S.
        backup (Callable): Backup law u_b.
        backup_set (Set | Callable): Backup set (the robust one).
        rollout (DisturbanceVertices): Vertex rollout (e.g. parameter_vertices, additive_vertices).
        horizon: Horizon T, in seconds.
        dt: Rollout step, in seconds.
        eps: Tightening subtracted from h_{S_T}. Default 0.
        chunk: States per compiled batch. Default 256.
    """

    def __init__(self, system: ControlAffine, safety, backup, backup_set, rollout, horizon: float, dt: float,
                 *, eps: float = 0.0, chunk: int = 256):
        from .analysis import _steps, sbi_value_fn

        ensure_x64()
        safety, backup_set = as_set(safety, system.n), as_set(backup_set, system.n)
        steps = _steps(horizon, dt)
        fns = [sbi_value_fn(f, safety, backup_set, dt, steps) for f in vertex_fields(system, backup, rollout)]

        def one(x):
            vals = [fn(x) for fn in fns]
            return jnp.min(jnp.stack([jnp.minimum(a - eps, b) for a, b in vals]))

        self._values = jax.jit(jax.vmap(one))
        self.n, self.chunk = system.n, int(chunk)

    def __call__(self, grid) -> np.ndarray:
        """The robust SBI value at every state of ``grid`` (..., n), shaped grid.shape[:-1]."""
        grid = np.asarray(grid, float)
        X = grid.reshape(-1, self.n)
        out = [np.asarray(self._values(X[i:i + self.chunk])) for i in range(0, X.shape[0], self.chunk)]
        return np.concatenate(out)[:X.shape[0]].reshape(grid.shape[:-1])


class WorstCaseReport(NamedTuple):
    """check_vertex_worst_case: do time-varying parameters within the box beat the corners?"""

    states: int
    signals: int
    worst_excess: float  # max over states of (min h over the corners) - (min h under the random signals); <= 0: ok
    fraction_beaten: float  # share of states where a random signal came closer to the boundary than every corner

    @property
    def ok(self) -> bool:
        return self.worst_excess <= 1e-9


def check_vertex_worst_case(rhs: Callable, system: ControlAffine, safety, backup, lower, upper, X0,
                            horizon: float, dt: float, *, signals: int = 16, switches: int = 8,
                            seed: int = 0) -> WorstCaseReport:
    """Sampled check of the vertex assumption: from each state of X0, min_{t > 0} min_i h_i along the plant's backup
    flow with parameters switching at random between interior values and corners (``signals`` random
    piecewise-constant signals of ``switches`` pieces) against the least over the constant corners.

    Returns:
        WorstCaseReport (``ok``: no random signal beat the corners on these samples).
    """
    ensure_x64()
    from .analysis import _steps

    safety = as_set(safety, system.n)
    lo, hi = np.atleast_1d(np.asarray(lower, float)), np.atleast_1d(np.asarray(upper, float))
    corners = np.array(list(itertools.product(*zip(lo, hi))))
    K = _steps(horizon, dt)
    rng = np.random.default_rng(seed)
    pieces = rng.integers(0, 2, size=(signals, switches, lo.size))  # mostly corners, switching in time
    mix = rng.random((signals, switches, lo.size)) < 0.25
    vals = np.where(pieces == 1, hi, lo)
    vals = np.where(mix, lo + (hi - lo) * rng.random((signals, switches, lo.size)), vals)
    idx = np.minimum((np.arange(K) * switches) // K, switches - 1)
    sigs = jnp.asarray(np.concatenate([np.repeat(corners[:, None], K, 1), vals[:, idx]], 0))  # (C + S, K, k)
    from .flow import rk_step

    def hmin(x0, th_seq):
        def body(x, th):
            x = rk_step(lambda y: rhs(y, backup(y), th), x, dt, "rk4")
            return x, jnp.min(safety.h(x))

        _, hs = jax.lax.scan(body, x0, th_seq)
        return jnp.min(hs)  # t > 0 only: at t = 0 every signal has the same h(x0)

    def one(x0):
        v = jax.vmap(lambda s: hmin(x0, s))(sigs)
        return jnp.min(v[:corners.shape[0]]) - jnp.min(v[corners.shape[0]:])

    ex = np.asarray(sampled_map(one, np.asarray(X0, float), chunk=64))
    return WorstCaseReport(int(ex.size), signals, float(np.max(ex)), float(np.mean(ex > 1e-9)))
