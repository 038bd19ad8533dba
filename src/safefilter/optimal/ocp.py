"""The backup optimal control problem (39) of Sec. V, solved with CasADi + IPOPT.

    min_u  J = int_0^T ( u^T R u + x^T Q x ) dt                      (43): R = 0.1, Q = diag(10, 1)
    s.t.   x' = f(x) + g(x) u,  x(0) = x0,  |u| <= u_max,  |x(t)| <= x_max,  h_b(x(T)) >= 0

(the paper writes argmax; with the positive cost (43) it is a minimisation).
Transcription: direct multiple shooting on ``intervals`` piecewise-constant
input intervals; inside each interval ``substeps`` RK4 steps integrate the
state *and* the running cost (the cost is a quadrature state, so it is
integrated with the same RK4 as the dynamics). The state box is imposed at
every RK4 sub-step (nodes and the intermediate sub-step states), the
terminal constraint h_b(x_N) = level - (x_N - c)^T P (x_N - c) >= 0 at the
last node. With piecewise-constant u the transcription is *exactly* the
fixed-step RK4 of ``safefilter.flow`` with dt = T / (intervals * substeps),
so re-simulating u*(t) with the library reproduces the OCP trajectory.

Feasibility of an initial state means: IPOPT reported success
(``Solve_Succeeded`` / ``Solved_To_Acceptable_Level``) and the returned
point satisfies every constraint to ``feas_tol`` (re-checked here, not taken
on trust). A failed solve is recorded as infeasible with its status string;
IPOPT's ``Infeasible_Problem_Detected`` is local evidence, not a proof, so
the feasible set is, if anything, under-estimated.

Settings are a frozen, JSON-able dataclass: their hash keys the dataset cache
(``safefilter.optimal.dataset``) and the per-process solver cache here.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Callable

import numpy as np

_EXTRA_HINT = "pip install 'safefilter[optimal]'  (or: pip install casadi)"

SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def _casadi():
    try:
        import casadi
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(f"the backup OCP needs CasADi (with IPOPT): {_EXTRA_HINT}") from e
    return casadi


# --------------------------------------------------------------------------- models
# name -> (n, m, f(ca, x, u) -> casadi expression of x'). Models are named (not
# passed as callables) so that settings stay picklable, hashable and JSON-able.
# Apps register theirs when their package is imported (the pendulum's is
# safefilter.apps.pendulum.model.casadi_rhs, the formula of its JAX system).

MODELS: dict[str, tuple[int, int, Callable]] = {}


def register_model(name: str, n: int, m: int, f: Callable) -> None:
    """Add a model ``f(ca, x, u) -> x'`` (CasADi symbolic, ``ca`` is the casadi module).

    Register it at import time of a module the workers also import (the
    process pool uses 'spawn'): the registry is per process. A model named
    like an app is found without that: see model_spec.
    """
    MODELS[name] = (int(n), int(m), f)


def model_spec(name: str) -> tuple[int, int, Callable]:
    """(n, m, f) of the model ``name``. A name not registered yet is looked up in the app registry:
    importing the app registers its model (so spawned workers find it too)."""
    if name not in MODELS:
        from ..apps import registry

        if name in registry.names():
            registry.get(name)
    if name not in MODELS:
        raise ValueError(f"unknown OCP model {name!r}; known: {sorted(MODELS)} (see register_model)")
    return MODELS[name]


@dataclass(frozen=True)
class OCPSettings:
    """Everything that defines the backup OCP (39) and its numerical solution."""

    model: str = "pendulum"
    horizon: float = 5.0
    intervals: int = 50
    substeps: int = 4
    u_max: tuple = (1.5,)
    x_max: tuple = (np.pi, np.pi)  # state box |x_i| <= x_max_i (the safety set S-bar)
    P: tuple = ((1.0, 0.0), (0.0, 1.0))  # terminal ellipsoid level - (x-c)^T P (x-c) >= 0
    level: float = 1.0
    center: tuple = (0.0, 0.0)
    R: tuple = (0.1,)  # running cost u^T diag(R) u + x^T diag(Q) x, eq. (43)
    Q: tuple = (10.0, 1.0)
    guess_K: tuple = ((3.0, 3.0),)  # initial guess: roll out u = clip(-K x)
    warm_start: bool = True  # try the previous feasible solution of the chunk first
    tol: float = 1e-8
    max_iter: int = 300
    feas_tol: float = 1e-6
    extra: tuple = field(default=())  # extra IPOPT options as ((name, value), ...)

    def __post_init__(self):
        def tup(v):
            return tuple(tup(a) for a in v) if isinstance(v, (list, tuple, np.ndarray)) else float(v)

        for name in ("u_max", "x_max", "P", "center", "R", "Q", "guess_K"):
            object.__setattr__(self, name, tup(getattr(self, name)))
        object.__setattr__(self, "extra", tuple((str(k), v) for k, v in self.extra))
        n, m, _ = model_spec(self.model)
        if not (self.horizon > 0 and self.intervals >= 1 and self.substeps >= 1):
            raise ValueError("horizon must be > 0, intervals and substeps >= 1")
        if len(self.u_max) != m or len(self.R) != m:
            raise ValueError(f"model {self.model!r} has {m} inputs: u_max and R need {m} entries")
        if len(self.x_max) != n or len(self.Q) != n or len(self.center) != n or np.shape(self.P) != (n, n):
            raise ValueError(f"model {self.model!r} has {n} states: x_max, Q, center need {n} entries, P ({n}, {n})")
        if np.shape(self.guess_K) != (m, n):
            raise ValueError(f"guess_K must have shape ({m}, {n})")
        if not self.level > 0:
            raise ValueError("terminal level must be positive")

    @property
    def n(self) -> int:
        return model_spec(self.model)[0]

    @property
    def m(self) -> int:
        return model_spec(self.model)[1]

    @property
    def dt(self) -> float:
        """Length of one input interval."""
        return self.horizon / self.intervals

    def to_dict(self) -> dict:
        return asdict(self)

    def key(self) -> str:
        """Stable hash of the settings (hex), for cache folders."""
        text = json.dumps(self.to_dict(), sort_keys=True, default=repr)
        return hashlib.sha256(text.encode()).hexdigest()

    def h_b(self, x) -> np.ndarray:
        """Terminal function level - (x-c)^T P (x-c) for states x (..., n), NumPy."""
        d = np.asarray(x, float) - np.asarray(self.center)
        return self.level - np.einsum("...i,ij,...j->...", d, np.asarray(self.P), d)

    @classmethod
    def for_pendulum(cls, pend, horizon: float = 5.0, **kw) -> "OCPSettings":
        """Settings for ``safefilter.apps.pendulum.make(...)``: its input bound, safety box and
        backup set (the Lyapunov ellipsoid of its linear backup law) as the terminal set S_b."""
        bs = pend.backup_set
        return cls(model="pendulum", horizon=horizon, u_max=tuple(pend.system.u_max),
                   x_max=tuple(pend.safety.upper), P=bs.P, level=bs.level, center=bs.center,
                   guess_K=(tuple(pend.K),), **kw)

    def replace(self, **kw) -> "OCPSettings":
        return replace(self, **kw)


@dataclass
class OCPSolution:
    """Result of one solve of (39) from x0."""

    x0: np.ndarray
    feasible: bool
    u0: np.ndarray  # u*(x0) = first input, eq. (38) (NaN if infeasible)
    cost: float  # J (NaN if infeasible)
    status: str  # IPOPT return status
    iterations: int  # IPOPT iterations, summed over the tries
    solve_time: float  # wall seconds, summed over the tries
    U: np.ndarray  # (intervals, m) piecewise-constant inputs (last try)
    X: np.ndarray  # (intervals + 1, n) node states (last try)
    violation: float  # max constraint violation of the returned point
    tries: int


class BackupOCP:
    """The transcribed NLP of (39), built once and solved for many x0."""

    def __init__(self, settings: OCPSettings):
        ca = _casadi()
        self.settings = s = settings
        n, m, f = model_spec(s.model)
        self.n, self.m = n, m
        N, M = s.intervals, s.substeps
        h = s.dt / M
        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", m)
        Rm, Qm = np.asarray(s.R), np.asarray(s.Q)
        L = ca.dot(Rm * u, u) + ca.dot(Qm * x, x)
        fz = ca.Function("fz", [x, u], [f(ca, x, u), L])

        def rk4(xk, uk):  # one RK4 step of (x, cost)
            k1, l1 = fz(xk, uk)
            k2, l2 = fz(xk + 0.5 * h * k1, uk)
            k3, l3 = fz(xk + 0.5 * h * k2, uk)
            k4, l4 = fz(xk + h * k3, uk)
            return xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), h / 6 * (l1 + 2 * l2 + 2 * l3 + l4)

        xi, ci, inter = x, 0, []
        for j in range(M):
            xi, dc = rk4(xi, u)
            ci = ci + dc
            if j < M - 1:
                inter.append(xi)
        inter_mat = ca.horzcat(*inter) if inter else ca.SX(n, 0)
        self.F = ca.Function("F", [x, u], [xi, ci, inter_mat], ["x", "u"], ["xf", "cost", "inter"])

        Xs = [ca.MX.sym(f"X{k}", n) for k in range(N + 1)]
        Us = [ca.MX.sym(f"U{k}", m) for k in range(N)]
        J, g, lbg, ubg = 0, [], [], []
        xmax = np.asarray(s.x_max)
        for k in range(N):
            xf, ck, ik = self.F(Xs[k], Us[k])
            J = J + ck
            g.append(Xs[k + 1] - xf)
            lbg += [0.0] * n
            ubg += [0.0] * n
            if M > 1:
                g.append(ca.vec(ik))
                lbg += list(np.tile(-xmax, M - 1))
                ubg += list(np.tile(xmax, M - 1))
        d = Xs[N] - np.asarray(s.center)
        g.append(s.level - ca.dot(d, ca.mtimes(ca.DM(np.asarray(s.P)), d)))
        lbg.append(0.0)
        ubg.append(np.inf)
        # variable order: X_0 .. X_N, then U_0 .. U_{N-1}
        w = ca.vertcat(*Xs, *Us)
        self._nX = n * (N + 1)
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        self._lbx_base = np.concatenate([np.tile(-xmax, N + 1), np.tile(-np.asarray(s.u_max), N)])
        self._ubx_base = np.concatenate([np.tile(xmax, N + 1), np.tile(np.asarray(s.u_max), N)])
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": s.tol,
                "ipopt.max_iter": int(s.max_iter), "error_on_fail": False}
        opts.update({f"ipopt.{k}": v for k, v in s.extra})
        self.solver = ca.nlpsol("backup_ocp", "ipopt", {"x": w, "f": J, "g": ca.vertcat(*g)}, opts)

    # ------------------------------------------------------------------ helpers
    def rollout(self, x0, U) -> tuple[np.ndarray, float]:
        """Node states (N+1, n) and cost of the piecewise-constant inputs U (N, m), with the OCP's RK4."""
        X = [np.asarray(x0, float)]
        J = 0.0
        for k in range(self.settings.intervals):
            xf, c, _ = self.F(X[-1], U[k])
            X.append(np.asarray(xf).ravel())
            J += float(c)
        return np.array(X), J

    def guess_linear(self, x0) -> tuple[np.ndarray, np.ndarray]:
        """Initial guess: roll out u = clip(-K x) (the linear backup law) with the OCP's integrator."""
        s = self.settings
        K = np.asarray(s.guess_K)
        umax = np.asarray(s.u_max)
        X, U = [np.asarray(x0, float)], []
        for _ in range(s.intervals):
            uk = np.clip(-K @ X[-1], -umax, umax)
            xf, _, _ = self.F(X[-1], uk)
            U.append(uk)
            X.append(np.clip(np.asarray(xf).ravel(), -np.asarray(s.x_max), np.asarray(s.x_max)))
        return np.array(X), np.array(U)

    def _pack(self, X, U):
        return np.concatenate([np.asarray(X).ravel(), np.asarray(U).ravel()])

    def _unpack(self, w):
        w = np.asarray(w).ravel()
        N, n, m = self.settings.intervals, self.n, self.m
        return w[:self._nX].reshape(N + 1, n), w[self._nX:].reshape(N, m)

    # ------------------------------------------------------------------ solve
    def solve_once(self, x0, guess):
        """One IPOPT solve from the primal guess (X, U). Returns (X, U, cost, status, iters, time, violation)."""
        x0 = np.asarray(x0, float)
        lbx, ubx = self._lbx_base.copy(), self._ubx_base.copy()
        lbx[:self.n] = ubx[:self.n] = x0  # x(0) = x0 as a fixed variable
        w0 = self._pack(*guess)
        w0[:self.n] = x0
        t0 = time.perf_counter()
        sol = self.solver(x0=w0, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
        dt = time.perf_counter() - t0
        st = self.solver.stats()
        w = np.asarray(sol["x"]).ravel()
        gv = np.asarray(sol["g"]).ravel()
        viol = max(float(np.max(np.maximum(self.lbg - gv, 0.0), initial=0.0)),
                   float(np.max(np.maximum(gv - self.ubg, 0.0), initial=0.0)),
                   float(np.max(np.maximum(lbx - w, 0.0))), float(np.max(np.maximum(w - ubx, 0.0))))
        X, U = self._unpack(w)
        # IPOPT relaxes bounds by ~1e-8 (bound_relax_factor): project the inputs back into U,
        # so u* is admissible exactly (the change is within the feasibility tolerance).
        U = np.clip(U, -np.asarray(self.settings.u_max), np.asarray(self.settings.u_max))
        return X, U, float(sol["f"]), str(st.get("return_status", "unknown")), int(st.get("iter_count", -1)), dt, viol

    def solve(self, x0, warm: tuple | None = None) -> OCPSolution:
        """Solve (39) from x0: first from ``warm`` (X, U) if given, then (if that fails) from the linear-law guess."""
        s = self.settings
        x0 = np.asarray(x0, float).reshape(self.n)
        guesses = ([warm] if warm is not None else []) + [self.guess_linear(x0)]
        iters, ttot = 0, 0.0
        for i, guess in enumerate(guesses):
            X, U, J, status, it, dt, viol = self.solve_once(x0, guess)
            iters += max(it, 0)
            ttot += dt
            ok = status in SUCCESS_STATUSES and viol <= s.feas_tol and np.all(np.isfinite(U))
            if ok:
                return OCPSolution(x0, True, U[0].copy(), J, status, iters, ttot, U, X, viol, i + 1)
        return OCPSolution(x0, False, np.full(self.m, np.nan), float("nan"), status, iters, ttot, U, X, viol,
                           len(guesses))


_SOLVER_CACHE: dict[str, BackupOCP] = {}


def get_ocp(settings: OCPSettings) -> BackupOCP:
    """The BackupOCP for these settings, built once per process."""
    k = settings.key()
    if k not in _SOLVER_CACHE:
        _SOLVER_CACHE[k] = BackupOCP(settings)
    return _SOLVER_CACHE[k]


def solve_states(settings: OCPSettings, states) -> dict[str, np.ndarray]:
    """Solve (39) for each row of ``states`` (B, n), in order, warm-starting from the previous feasible one.

    Returns arrays: feasible (B,), u0 (B, m), cost (B,), status (B,) str, iterations (B,),
    solve_time (B,), violation (B,), tries (B,), U (B, intervals, m).
    Deterministic: the same states in the same order give the same results.
    """
    ocp = get_ocp(settings)
    states = np.asarray(states, float).reshape(-1, settings.n)
    B, N, m = states.shape[0], settings.intervals, settings.m
    out = {"feasible": np.zeros(B, bool), "u0": np.full((B, m), np.nan), "cost": np.full(B, np.nan),
           "status": np.empty(B, dtype="U40"), "iterations": np.zeros(B, np.int64),
           "solve_time": np.zeros(B), "violation": np.zeros(B), "tries": np.zeros(B, np.int64),
           "U": np.full((B, N, m), np.nan)}
    warm = None
    for i, x0 in enumerate(states):
        r = ocp.solve(x0, warm if settings.warm_start else None)
        out["feasible"][i] = r.feasible
        out["u0"][i] = r.u0
        out["cost"][i] = r.cost
        out["status"][i] = r.status
        out["iterations"][i] = r.iterations
        out["solve_time"][i] = r.solve_time
        out["violation"][i] = r.violation
        out["tries"][i] = r.tries
        if r.feasible:
            out["U"][i] = r.U
            warm = (r.X, r.U)
    return out
