"""The implicit filter's QP for sets of many components (issue #12): a few rows per constraint time, all verified.

A safety set of N components (a point cloud, eq. (65): h_i = |p - p_i|^2 - r^2)
gives N (N_b + 1) rows of (21): 505 000 for 5000 points over 1 s. Here the
rollout stores only x_k, V_k = Q(t_k) g(x0) and dx_k = f_cl(x_k). After it,
the residual a_i z - l_i = grad h_i (dx_k + V_k (z - u_b(x0))) + alpha(h_i - eps_i)
of every component at every constraint time is one vectorised pass
(``Set.rates``: a closed form for a point cloud, a JVP per state otherwise),
for each part of an ``Intersection`` separately:

1. at the box-clipped target z0: if it meets every component and (21a), z0
   is the exact answer (no rows, no QP);
2. else the ``rows_per_step`` components least satisfied at z0 per part and
   constraint time get rows (``Set.components``: no N x n Jacobian), and the
   QP is solved on them and all of (21a);
3. its answer z is verified against every component at every constraint
   time; per part, the worst violated component in each of GROW_BLOCKS (m + 1)
   blocks of constraint times joins the working set and the QP is solved
   again, at most ``working_set_rounds`` times.

A part of at most DENSE_COMPONENTS components (a box, the manipulator's
human and torque sets) instead gets every row of (21) once, after the
rollout, from its m directional derivatives per state along the
sensitivities (``Set.rates`` vmapped over them) and the values at z0 of
step 1 (the derivative along f_cl(x_k) follows from them): the checks of
steps 1 and 3 are then products with those rows and the kept rows gathers of
them, with no further evaluation of h (for the manipulator the Jacobians per
kept row cost 2.8 ms per part and round, the m + 1 directions 1.4 ms once).
A set gets cheap ``rates`` by overriding it (the manipulator's sets evaluate
all states in one elementwise pass, apps/manipulator/soa.py).

Kept rows are a subset of (21): an answer meeting every component is the
exact answer of the full QP, and infeasible on them is infeasible on all. An
answer not verified is never used (FALLBACK_SOLVER, ``info.extra.converged``
False). Why after the rollout: XLA CPU compiles the rollout loop into one
kernel that does not vectorise thousands of components per step (measured
~5x slower); why growth rounds under lax.cond and not a while loop: the same
(~10x).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..flow import rollout_observe
from ..qp import QPResult, QPStatus
from ..sets import Intersection, Set
from ..systems import matvec
from .base import FEASIBILITY_TOL, Assembly, _as_result, _finish, box_target, cap_target, prepare
from .working_set import WorkingSetExtra

# Parts of at most this many components get every row of (21) from m directional derivatives per
# state, once; larger ones (point clouds) are evaluated along one direction per check (module docstring).
DENSE_COMPONENTS = 64
# Each growth round adds, per part, the worst violated row in each of GROW_BLOCKS (m + 1) blocks of
# constraint times (not one per time: a QP over more than ~600 rows x 6 measured 5-10x slower per
# iteration on XLA CPU, benchmarks/manipulator.py).
GROW_BLOCKS = 4


def constraint_rows(h, J, dx, V, alpha_h, ub0):
    """Rows a u >= l of (21) at one constraint time: a = grad h Q g0, l = -(grad h Q f0 + alpha(h - eps)).

    With Q f0(u) = dx + V (u - u_b(x0)) (see ImplicitFilter._assemble). Returns (h, a, l).
    """
    a = jnp.sum(J[:, :, None] * V[None], axis=1)  # (N, m); not a dot: XLA CPU calls out for tiny dots
    return h, a, -(matvec(J, dx) - matvec(a, ub0) + alpha_h)


def directional_rows(h_fn: Callable, x, dx, V, alpha_fn: Callable, ub0):
    """The rows of ``constraint_rows`` from m + 1 directional derivatives of h at x (along dx = f_cl(x) and the
    m columns of V) instead of the full Jacobian: inside the rollout loop the Jacobian of a set that is not
    affine (n JVPs and a product with V) made the 2-input point mass's rows cost 129 us over the bare
    rollout, these 63 us (BENCHMARKS.md, "Multi-input implicit filters"). ``alpha_fn(h)`` gives
    alpha(h - eps). Returns (h, a, l)."""
    dirs = jnp.concatenate([dx[None], jnp.moveaxis(V, -1, 0)])  # (m + 1, n)
    h, D = jax.vmap(lambda w: jax.jvp(h_fn, (x,), (w,)), out_axes=(None, 0))(dirs)  # (N,), (m + 1, N)
    a = jnp.moveaxis(D[1:], 0, -1)  # (N, m): grad h Q g0
    return h, a, -(D[0] - matvec(a, ub0) + alpha_fn(h))


def smallest_rows(r, k: int, block: int = 64):
    """(B, k) indices of small entries of each column of r (N, B), and each column's minimum (B,).

    The first index is the exact argmin; the other k - 1 are the next
    smallest within the argmin's block of ``block`` entries (a heuristic
    choice of rows, which the caller verifies). Two stages, because a
    variadic argmin over thousands of entries is slow on XLA CPU (measured
    4x the cost of the min): block minima, then the argmin inside the
    winning block. A column with NaN gives a NaN minimum (caught by the caller).
    """
    N, B = r.shape
    bs = min(block, N)
    nb = -(-N // bs)
    blocks = jnp.pad(r, ((0, nb * bs - N), (0, 0)), constant_values=jnp.inf).reshape(nb, bs, B)
    jb = jnp.argmin(jnp.min(blocks, axis=1), axis=0)  # (B,)
    sub = jnp.take_along_axis(blocks, jb[None, None, :], axis=0)[0]  # (bs, B)
    out, first = [], None
    for j in range(k):
        i = jnp.argmin(sub, axis=0)
        if j == 0:
            first = jnp.take_along_axis(sub, i[None, :], axis=0)[0]
        out.append(jnp.minimum(jb * bs + i, N - 1))
        sub = jnp.where(jnp.arange(bs)[:, None] == i[None, :], jnp.inf, sub)
    return jnp.stack(out, axis=1), first


def parts(safety: Set, eps: np.ndarray) -> list[tuple[Set, float | np.ndarray]]:
    """The parts of an Intersection (else the set itself), each with its margins: one number when all equal.

    Parts are evaluated and reduced one by one: concatenating a point cloud's
    (B, N) values with a box's costs more than evaluating them (measured 6x).
    """
    sets = list(safety.sets) if isinstance(safety, Intersection) else [safety]
    out, start = [], 0
    for part in sets:
        e = np.asarray(eps[start:start + part.num_constraints], dtype=np.float64)
        start += e.size
        out.append((part, float(e[0]) if np.all(e == e[0]) else e))
    return out


def reduced_step(filt, pb, x0, u_des):
    """(u, FilterInfo) of an ImplicitFilter ``filt`` at x0 for the bound problem ``pb`` (see the module docstring)."""
    s, m, k = pb.system, filt.system.m, filt.rows_per_step
    lb, ub = jnp.asarray(s.u_min), jnp.asarray(s.u_max)
    g0, ub0 = s.g(x0), pb.backup(x0)
    u_fb = s.clip(ub0)
    empty = Assembly(jnp.eye(m), -u_des, jnp.zeros((0, m)), jnp.zeros(0), lb, ub, u_fb, 0.0, 0.0)
    z0 = box_target(jnp, cap_target(jnp, empty, m))  # what prepare() will call z_box
    alpha, split = filt.alpha, parts(pb.safety, filt.epsilon)

    def roll(f_cl):  # the rollout only: components are evaluated after it, vectorised (in the scan: ~5x slower)
        stored, (xT, VT) = rollout_observe(f_cl, x0, g0, filt.dt, filt.steps, lambda x, V, dx: (x, V, dx),
                                           filt.stride, filt.integrator, None, filt.interpolate)
        hb = pb.backup_set.h(xT)
        term = constraint_rows(hb, pb.backup_set.jacobian(xT), f_cl(xT), VT, filt.alpha_b(hb), ub0)
        return stored, xT, VT, hb, term

    stored, xT, VT, hb, term = pb.over_vertices(roll)
    X, Vs, DX = (a.reshape((-1,) + a.shape[-d:]) for a, d in zip(stored, (1, 2, 1)))
    B = X.shape[0]  # constraint times (x vertices)

    def margin(h, eps):  # alpha(h - eps_i) for (N_p, B) values of a part
        return alpha(h - (eps if isinstance(eps, float) else eps[:, None]))

    # parts of few components: every row of (21) once, from the m sensitivity directions per state
    # (Set.rates vmapped over them) and the values at z0 (already computed for the shortcut below: its
    # residual r0 = a z0 - l gives l = a z0 - r0, so the direction f_cl(x_k) is not evaluated again);
    # then the checks and the rows below are products and gathers. Gradients per kept row
    # (Set.components) cost a full Jacobian per state: measured 2.8 ms per part and round for the
    # manipulator's 151 states, vs 1.4 ms once for m + 1 directions (benchmarks/manipulator.py).
    def dense_rows(values):  # {part index: (h, a, l) of every row}, for the parts of at most DENSE_COMPONENTS
        dirs = jnp.moveaxis(Vs, -1, 0)  # (m, B, n): Q(t_k) g(x0)
        out = {}
        for j, (part, eps) in enumerate(split):
            if part.num_constraints <= DENSE_COMPONENTS:
                h, r0 = values[j]
                _, D = jax.vmap(lambda W, part=part: part.rates(X, W), out_axes=(None, 0))(dirs)
                a = jnp.moveaxis(D, 0, -1)  # (N_p, B, m): grad h_i Q(t_k) g(x0)
                out[j] = (h, a, matvec(a, z0) - r0)  # (h, a, l) of (21b): a z0 - l = r0
        return out

    def every(z, dense):  # per part: h and a_i z - l_i of its components at every constraint time, (N_p, B) each
        W = None
        out = []
        for j, (part, eps) in enumerate(split):
            if j in dense:
                h, a, l = dense[j]
                out.append((h, matvec(a, z) - l))
                continue
            W = DX + matvec(Vs, z - ub0) if W is None else W
            h, dh = part.rates(X, W)
            out.append((h, dh + margin(h, eps)))
        return out

    def rows_at(j, t, comp, dense):  # rows (G, m), (G,) of part j's components comp (G,) at constraint times t (G,)
        part, eps = split[j]
        if j in dense:
            _, a, l = dense[j]
            return a[comp, t], l[comp, t]
        h, J = jax.vmap(lambda x, c: part.components(x, c[None]))(X[t], comp)
        e = eps if isinstance(eps, float) else jnp.asarray(eps)[comp][:, None]
        _, a, l = jax.vmap(lambda h, J, dx, V, e: constraint_rows(h, J, dx, V, alpha(h - e), ub0),
                           in_axes=(0, 0, 0, 0, None if isinstance(e, float) else 0))(h, J, DX[t], Vs[t], e)
        return a[:, 0], l[:, 0]

    def rows_of(idx, dense):  # rows (sum_p B k_p, m), (sum_p B k_p,) of the components idx (B, k_p) of each part p
        out = [rows_at(j, jnp.repeat(jnp.arange(B), i.shape[1]), i.reshape(-1), dense) for j, i in enumerate(idx)]
        return jnp.concatenate([o[0] for o in out]), jnp.concatenate([o[1] for o in out])

    # growth: per part, the constraint times in n_blocks contiguous blocks, the worst row of each block
    n_blocks = min(B, GROW_BLOCKS * (m + 1))
    bs = -(-B // n_blocks)

    def block_worst(v, i):  # (times, components, residuals) of the worst row per block; v, i (B,) per time
        vb = jnp.pad(v, (0, n_blocks * bs - B), constant_values=jnp.inf).reshape(n_blocks, bs)
        jb = jnp.argmin(vb, axis=1)
        t = jnp.minimum(jnp.arange(n_blocks) * bs + jb, B - 1)
        return t, i[t], v[t]

    # z0 along the one direction DX + V (z0 - u_b(x0)) for every part: enough when it passes (no rows then)
    values = every(z0, {})
    h_min = jnp.min(jnp.stack([jnp.min(h) for h, _ in values]))  # the exact h over every component
    r0_min = jnp.min(jnp.stack([jnp.min(r) for _, r in values]))
    n_kept = B * sum(min(k, part.num_constraints) for part, _ in split)
    rounds, grow_rows = filt.working_set_rounds, n_blocks * len(split)
    base = n_kept + term[1].reshape(-1, m).shape[0]

    def with_rows(a_k, l_k):  # kept rows, (21a), growth slots holding the trivial row 0 z >= -1
        A = jnp.concatenate([a_k.reshape(-1, m), term[1].reshape(-1, m), jnp.zeros((rounds * grow_rows, m))])
        return A, jnp.concatenate([l_k.reshape(-1), term[2].reshape(-1), -jnp.ones(rounds * grow_rows)])

    finite = (jnp.all(jnp.isfinite(xT)) & jnp.all(jnp.isfinite(VT)) & jnp.all(jnp.isfinite(ub0))
              & ~jnp.isnan(r0_min) & ~jnp.isnan(h_min))
    A, l = with_rows(jnp.zeros((n_kept, m)), -jnp.ones(n_kept))
    asm = Assembly(H=jnp.eye(m), c=-u_des, A=A, l=l, lb=lb, ub=ub, u_fallback=u_fb,
                   h_min=h_min, h_backup_end=jnp.min(hb), finite=finite)
    prep = prepare(asm, m)
    # z0 meets (21a) and every component at every constraint time: the exact answer, no rows kept, no solve
    shortcut = prep.z_box_ok & (r0_min >= -FEASIBILITY_TOL)

    def verify(z, dense):  # (all components hold at z, per part and block of times the worst violated row or 0 z >= -1)
        worst = [smallest_rows(r, 1) for _, r in every(z, dense)]
        ok = jnp.all(jnp.stack([jnp.all(v >= -FEASIBILITY_TOL) for _, v in worst]))  # NaN counts as violated
        new = [block_worst(v, i[:, 0]) for i, v in worst]
        rows = [rows_at(j, t, c, dense) for j, (t, c, _) in enumerate(new)]
        bad = jnp.concatenate([~(v >= -FEASIBILITY_TOL) for _, _, v in new])
        a_w, l_w = jnp.concatenate([a for a, _ in rows]), jnp.concatenate([l for _, l in rows])
        return ok, jnp.where(bad[:, None], a_w, 0.0), jnp.where(bad, l_w, -1.0)

    def solve(A, l, dense):  # the QP on the working set; its answer verified when it has one
        sol = _as_result(filt.qp.solve(asm.H, prep.asm.c, A, l, lb, ub))
        unverified = (jnp.bool_(False), jnp.zeros((grow_rows, m)), -jnp.ones(grow_rows))
        return (sol,) + jax.lax.cond(sol.status == QPStatus.SOLVED, lambda: verify(sol.u, dense),
                                     lambda: unverified)

    def working_set():  # keep the k components least satisfied at z0 per part and time, solve, verify, grow
        dense = dense_rows(values)  # only here: not needed when z0 passes
        A, l = with_rows(*rows_of([smallest_rows(r, min(k, r.shape[0]))[0] for _, r in values], dense))
        state, r = (A, l, solve(A, l, dense)), jnp.int32(1)
        # growth rounds unrolled under lax.cond, not a while loop: XLA CPU compiles a loop with a small
        # state into one kernel, which does not vectorise the (N, B) evaluation (measured ~10x slower)
        for i in range(rounds):
            def grow(state, i=i):
                A, l, (_, _, A_new, l_new) = state
                at = slice(base + i * grow_rows, base + (i + 1) * grow_rows)
                A, l = A.at[at].set(A_new), l.at[at].set(l_new)
                return A, l, solve(A, l, dense)

            more = (state[2][0].status == QPStatus.SOLVED) & ~state[2][1]
            state, r = jax.lax.cond(more, grow, lambda st: st, state), r + more
        A, l, (sol, ok, _, _) = state
        return A, l, sol, ok, r

    box = QPResult(prep.z_box, jnp.int32(QPStatus.SOLVED), jnp.int32(0))
    A, l, sol, ok, r = jax.lax.cond(shortcut, lambda: (A, l, box, jnp.bool_(True), jnp.int32(0)), working_set)
    prep = prepare(asm._replace(A=A, l=l), m)  # the rows the answer is judged on (and every component: ok)
    status = jnp.where(ok | (sol.status != QPStatus.SOLVED), sol.status, QPStatus.FAILED)
    u, status, slack, n_active, _ = _finish(jnp, prep, sol.u, status, m)
    rows_used = jnp.sum(jnp.any(A != 0.0, axis=1) | (l != -1.0))
    extra = WorkingSetExtra(rows_used.astype(jnp.int32), r, ok | (sol.status != QPStatus.SOLVED))
    return u, filt._info(jnp, asm, status, slack, n_active, sol.iterations, extra)
