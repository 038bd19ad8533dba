"""Plain NumPy/SciPy reference implementation of the implicit safety filter.

This is the speed baseline for the benchmarks and an independent cross-check
of the JAX implementation.  It is deliberately straightforward: the backup
trajectory and its sensitivity are integrated with ``scipy.integrate.solve_ivp``
(RK45) and the resulting one-input QP is solved with the generic dense solver
``quadprog``.

Model (inverted pendulum), state ``x = [theta, theta_dot]``::

    x' = f(x) + g(x) u,   f(x) = [theta_dot, sin(theta)],   g(x) = [0, 1]
    |u| <= u_max

Backup law (smooth saturation)::

    u_b(x) = u_max * tanh(-(K @ x) / u_max)

Safety set: box ``|theta| <= pi``, ``|theta_dot| <= pi`` written as four
functions ``h(x) >= 0``.  Backup set: ellipsoid ``h_b(x) = c - x^T P x >= 0``.
"""

from __future__ import annotations

import time

import numpy as np
import quadprog
from scipy.integrate import solve_ivp

N_STATE = 2

# Safety box h(x) = H_GRAD @ x + H_OFFSET >= 0 (gradients are constant).
H_GRAD = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
H_OFFSET = np.array([np.pi, np.pi, np.pi, np.pi])


def f(x):
    """Drift f(x) = [theta_dot, sin(theta)]."""
    return np.array([x[1], np.sin(x[0])])


def g(x):
    """Input vector field g(x) = [0, 1]."""
    return np.array([0.0, 1.0])


def backup_law(x, K, u_max):
    """Smoothly saturated backup controller u_max * tanh(-(K @ x) / u_max)."""
    return u_max * np.tanh(-(K[0] * x[0] + K[1] * x[1]) / u_max)


def f_closed_loop(x, K, u_max):
    """Closed-loop backup dynamics f(x) + g(x) u_b(x)."""
    return f(x) + g(x) * backup_law(x, K, u_max)


def jac_closed_loop(x, K, u_max):
    """Analytic Jacobian of the closed-loop backup dynamics."""
    th = np.tanh(-(K[0] * x[0] + K[1] * x[1]) / u_max)
    sech2 = 1.0 - th * th  # d/ds tanh(s)
    return np.array([
        [0.0, 1.0],
        [np.cos(x[0]) - K[0] * sech2, -K[1] * sech2],
    ])


def rollout_with_sensitivity(x0, horizon, dt, K=(3.0, 3.0), u_max=1.5):
    """Integrate the backup flow and its sensitivity Q = d phi / d x0.

    Solves x' = f_cl(x), Q' = Df_cl(x) Q with x(0) = x0, Q(0) = I on
    [0, horizon] with RK45 (rtol=1e-8, atol=1e-10), sampled at t_k = k*dt,
    k = 0..N, N = round(horizon / dt).

    Returns
    -------
    xs : ndarray, shape (N+1, 2)
    Qs : ndarray, shape (N+1, 2, 2)
    """
    K = np.asarray(K, dtype=float)
    x0 = np.asarray(x0, dtype=float)
    n = N_STATE
    N = int(round(horizon / dt))
    t_eval = np.arange(N + 1) * dt
    t_eval[-1] = min(t_eval[-1], horizon)  # guard against round-off past t_span

    def rhs(t, z):
        x = z[:n]
        Q = z[n:].reshape(n, n)
        dx = f_closed_loop(x, K, u_max)
        dQ = jac_closed_loop(x, K, u_max) @ Q
        return np.concatenate([dx, dQ.ravel()])

    z0 = np.concatenate([x0, np.eye(n).ravel()])
    sol = solve_ivp(rhs, (0.0, horizon), z0, method="RK45", t_eval=t_eval,
                    rtol=1e-8, atol=1e-10)
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    Z = sol.y.T  # (N+1, n + n*n)
    xs = Z[:, :n]
    Qs = Z[:, n:].reshape(-1, n, n)
    return xs, Qs


class BaselineImplicitFilter:
    """Implicit (backup-trajectory) safety filter, NumPy/SciPy version.

    Parameters
    ----------
    P : (2, 2) array_like
        Shape matrix of the backup set h_b(x) = c - x^T P x.
    c : float
        Level of the backup set.
    horizon : float
        Backup horizon T.
    dt : float
        Spacing of the constraint times t_k = k * dt, k = 0..round(T/dt).
    alpha, alpha_b : float
        Class-K (linear) gains for the safety and terminal constraints.
    eps : float or (4,) array
        Robustness margin subtracted from the safety functions.
    K : (2,) array_like
        Backup feedback gain.
    u_max : float
        Input bound |u| <= u_max.
    """

    def __init__(self, P, c, horizon, dt, alpha=1.0, alpha_b=1.0, eps=0.0,
                 K=(3.0, 3.0), u_max=1.5):
        self.P = np.asarray(P, dtype=float)
        self.c = float(c)
        self.horizon = float(horizon)
        self.dt = float(dt)
        self.alpha = float(alpha)
        self.alpha_b = float(alpha_b)
        self.eps = np.broadcast_to(np.asarray(eps, dtype=float), (4,))  # per row of H_GRAD, or one value
        self.K = np.asarray(K, dtype=float)
        self.u_max = float(u_max)

    def h_backup(self, x):
        """Backup-set function h_b(x) = c - x^T P x."""
        return self.c - x @ self.P @ x

    def grad_h_backup(self, x):
        """Gradient of h_b: -2 P x (P assumed symmetric)."""
        return -2.0 * self.P @ x

    def constraints(self, x0):
        """Linear constraints a * u >= b from the backup trajectory.

        Returns (a, b), each of shape (m,), rows ordered as: safety constraints
        for k = 0..N (4 per time), the terminal constraint, then the two
        input bounds.
        """
        x0 = np.asarray(x0, dtype=float)
        xs, Qs = rollout_with_sensitivity(x0, self.horizon, self.dt,
                                          self.K, self.u_max)
        f0, g0 = f(x0), g(x0)

        # Safety: grad h_i Q_k (f0 + g0 u) + alpha (h_i(x_k) - eps) >= 0  (21b)
        Qf = Qs @ f0                      # (N+1, 2)
        Qg = Qs @ g0                      # (N+1, 2)
        h = xs @ H_GRAD.T + H_OFFSET      # (N+1, 4)
        a_safe = (Qg @ H_GRAD.T).ravel()
        b_safe = -((Qf @ H_GRAD.T) + self.alpha * (h - self.eps)).ravel()

        # Terminal: grad h_b(x_N) Q_N (f0 + g0 u) + alpha_b h_b(x_N) >= 0  (21a)
        xN = xs[-1]
        gb = self.grad_h_backup(xN)
        a_term = gb @ Qg[-1]
        b_term = -(gb @ Qf[-1] + self.alpha_b * self.h_backup(xN))

        # Input bounds: u >= -u_max, -u >= -u_max
        a = np.concatenate([a_safe, [a_term, 1.0, -1.0]])
        b = np.concatenate([b_safe, [b_term, -self.u_max, -self.u_max]])
        return a, b

    def __call__(self, x0, u_des):
        """Filter a desired input.

        Solves min (u - u_des)^2 s.t. the backup constraints with quadprog.
        Returns (u, status) with status "ok", or the clipped backup input
        u_b(x0) with status "fallback" if the QP is infeasible.
        """
        x0 = np.asarray(x0, dtype=float)
        a, b = self.constraints(x0)
        # quadprog: min 1/2 u G u - a_q u  s.t.  C^T u >= b
        G = np.array([[2.0]])
        a_q = np.array([2.0 * float(u_des)])
        C = a.reshape(1, -1)
        try:
            u = quadprog.solve_qp(G, a_q, C, b, 0)[0][0]
        except ValueError:
            u_b = backup_law(x0, self.K, self.u_max)
            return float(np.clip(u_b, -self.u_max, self.u_max)), "fallback"
        return float(u), "ok"


if __name__ == "__main__":
    filt = BaselineImplicitFilter(P=[[2.0, 0.5], [0.5, 1.0]], c=0.5,
                                  horizon=1.0, dt=0.01, eps=0.02)
    x0 = np.array([0.5, 0.2])
    u_des = 1.0

    u, status = filt(x0, u_des)  # warm-up
    times = []
    for _ in range(200):
        t0 = time.perf_counter()
        u, status = filt(x0, u_des)
        times.append(time.perf_counter() - t0)
    med_us = np.median(times) * 1e6
    print(f"median time per call: {med_us:.1f} us  (200 calls)")
    print(f"u = {u:.10f}  status = {status}")
