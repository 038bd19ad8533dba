"""Exact dual active-set (Goldfarb-Idnani) solver for the filter QPs, in JAX.

    minimize 1/2 z^T H z + c^T z   s.t.   A z >= l,   lb <= z <= ub,   H diagonal > 0

Why a dual method: its natural start is the unconstrained minimiser over the
box, the box-clipped target t_box = clip(-c / diag H, lb, ub) (dual feasible,
with the clipped bounds active), and a violated constraint that cannot be
added certifies infeasibility. Why H diagonal matters: with y = sqrt(H)(z - t),
t = -c / diag H, the QP is the least-distance problem min 1/2 |y|^2 s.t.
M y >= beta (M = G H^-1/2, G all constraint normals), so on an active set W
the KKT system reduces to the k x k Gram system (M_W M_W^T) lambda_W = beta_W,
y = M_W^T lambda_W (range-space method, k <= d).

Each iteration (Goldfarb & Idnani, 1983): pick the most violated constraint
q, step along the direction that keeps W's equalities while raising q's
multiplier; either q becomes active (full step, W + q) or an active
multiplier hits zero first (partial step, that constraint leaves W). The
inverse Gram matrix of W is kept in d fixed slots (free slots hold the
identity) and updated by rank-one Schur-complement formulas, so an iteration
is O(d (p + d)) with no factorisation. Linear dependence of q on W (duplicate
rows, rows parallel to bounds, more than d constraints active at the answer)
is detected by the Schur complement; dependent q with no multiplier that can
leave proves infeasibility (Farkas). At the end lambda_W is recomputed from
the exact Gram matrix by iterative refinement and the answer is checked
(rows to 1e-9, multipliers >= 0) before SOLVED is reported.

Everything is fixed-shape and branch-free (one ``lax.while_loop``), so it runs
under jit, vmap (the loop then runs to the batch's largest iteration count)
and lax.scan.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .core import QPStatus

Array = jax.Array

ROW_TOL = 1e-9  # SOLVED needs (l_i - a_i z) / max(1, |a_i|) <= ROW_TOL for every row
ADD_TOL = 1e-12  # a constraint is violated when its unit-row slack < -ADD_TOL (1 + |b_j| + |z|_inf)
DEPENDENT_TOL = 1e-10  # q depends on W when its Schur complement <= DEPENDENT_TOL |m_q|^2
DUAL_TOL = 1e-8  # SOLVED needs every active multiplier >= -DUAL_TOL (1 + max lambda)
WARM_PRIORITY = 1e6  # violated warm-start rows are picked before any other violated constraint


class ActiveSetResult(NamedTuple):
    """A QPResult (u, status, iterations) plus the final active set, for warm starts and reports."""

    u: Array  # (d,)
    status: Array  # int32, a QPStatus
    iterations: Array  # int32, Goldfarb-Idnani steps (adds + drops)
    active: Array  # (p,) bool, rows in the final active set
    active_lb: Array  # (d,) bool, lower bounds in it
    active_ub: Array  # (d,) bool, upper bounds in it



class _Problem(NamedTuple):
    """The QP as G z >= b over all constraints (unit rows, then lb, then -ub), built once."""

    G: Array  # (n_c, d)
    b: Array  # (n_c,)
    tol: Array  # (n_c,) ADD_TOL (1 + |b_j|)
    prio: Array  # (n_c,) selection weight of a violated constraint (warm rows first)
    scale: Array  # (n_c,) unit-row slack to (l_i - a_i z) / max(1, |a_i|); 0 for bounds (the answer is clipped)
    t: Array  # (d,) unconstrained minimiser -c / diag H
    h_isqrt: Array  # (d,) diag H^-1/2
    lb: Array  # (d,)
    ub: Array  # (d,)
    h: Array  # (d,) diag H
    ok: Array  # the data are usable (else FAILED)


class _State(NamedTuple):
    it: Array  # Goldfarb-Idnani steps done; -1 before the start pass
    status: Array  # -1 while running, else a QPStatus
    slot: Array  # (S,) int, constraint held by each of the S = d slots
    used: Array  # (S,) bool
    n_rows: Array  # (S, d) active normals in y-space, m_j = g_j diag H^-1/2; zero in free slots
    kinv: Array  # (S, S) inverse Gram matrix (M_W M_W^T)^-1 on used slots, identity on free ones
    lam: Array  # (S,) multipliers of the used slots, >= 0
    in_w: Array  # (n_c,) bool, constraint j in W
    q: Array  # constraint being added (-1: none)
    lam_q: Array  # its multiplier so far
    y: Array  # (d,) M_W^T lambda_W + lam_q m_q
    z: Array  # (d,) t + diag H^-1/2 y


def _matvec(G: Array, x: Array) -> Array:
    """G x as a multiply-and-sum (XLA CPU calls out to a library for tiny dots)."""
    return jnp.sum(G * x, axis=-1)


def _argmin(x: Array) -> Array:
    """First index of the minimum, by two plain reductions (cheaper in XLA CPU loops than a variadic argmin)."""
    i = jnp.arange(x.shape[0], dtype=jnp.int32)
    return jnp.min(jnp.where(x == jnp.min(x), i, x.shape[0]))


def _data_ok(H: Array, c: Array, A: Array, l: Array, lb: Array, ub: Array) -> Array:
    """H diagonal with positive finite diagonal; c, A finite; l, lb, ub not NaN, infinite only where harmless."""
    h = jnp.diagonal(H)
    return (jnp.all(jnp.isfinite(h) & (h > 0)) & jnp.all(H == jnp.diag(h)) & jnp.all(jnp.isfinite(c))
            & jnp.all(jnp.isfinite(A)) & jnp.all(~jnp.isnan(l) & (l < jnp.inf))
            & jnp.all(~jnp.isnan(lb) & (lb < jnp.inf)) & jnp.all(~jnp.isnan(ub) & (ub > -jnp.inf)))


def _problem(H, c, A, l, lb, ub, warm) -> _Problem:
    """The constraints as unit rows G z >= b, and what the steps and the final check need."""
    p, d = A.shape
    ok = _data_ok(H, c, A, l, lb, ub)
    # sanitised so that nothing can become NaN; `ok` decides FAILED
    h = jnp.where(ok, jnp.diagonal(H), 1.0)
    c, A, l = (jnp.where(ok, x, 0.0) for x in (c, A, l))
    lb, ub = jnp.where(ok, lb, -1.0), jnp.where(ok, ub, 1.0)
    nrm = jnp.sqrt(jnp.sum(A * A, axis=1))
    sc = jnp.where(nrm > 1e-12, nrm, 1.0)  # rows ~ 0 stay unscaled
    eye = jnp.eye(d, dtype=A.dtype)
    b = jnp.concatenate([l / sc, lb, -ub])
    prio = jnp.ones(p) if warm is None else jnp.where(warm, WARM_PRIORITY, 1.0)
    t = -c / h
    h_isqrt = 1.0 / jnp.sqrt(h)
    return _Problem(jnp.concatenate([A / sc[:, None], eye, -eye]), b, ADD_TOL * (1.0 + jnp.abs(b)),
                    jnp.concatenate([prio, jnp.ones(2 * d)]),
                    jnp.concatenate([sc / jnp.maximum(1.0, nrm), jnp.zeros(2 * d)]), t, h_isqrt, lb, ub, h, ok)


def _start(pr: _Problem) -> _State:
    """The dual-feasible start: the box-clipped target, its clipped bounds active (slot i <-> variable i)."""
    d = pr.t.shape[0]
    p = pr.b.shape[0] - 2 * d
    t, lb, ub, h, h_isqrt = pr.t, pr.lb, pr.ub, pr.h, pr.h_isqrt
    eye = jnp.eye(d, dtype=t.dtype)
    at_lb = t < lb
    at_ub = (t > ub) & ~at_lb  # lb > ub: one of them; the other is then found dependent (INFEASIBLE)
    used = at_lb | at_ub
    lam = jnp.where(at_lb, h * (lb - t), jnp.where(at_ub, h * (t - ub), 0.0))  # H z + c = lambda (+-e_i)
    n_rows = jnp.where(used[:, None], eye * (jnp.where(at_lb, 1.0, -1.0) * h_isqrt)[:, None], 0.0)
    idx = jnp.arange(d)
    slot = jnp.where(at_lb, p + idx, p + d + idx)
    y = jnp.sum(n_rows * lam[:, None], axis=0)
    return _State(jnp.int32(0), jnp.where(pr.ok, -1, QPStatus.FAILED).astype(jnp.int32), slot, used, n_rows,
                  jnp.diag(jnp.where(used, h, 1.0)), lam, jnp.concatenate([jnp.zeros(p, bool), at_lb, at_ub]),
                  jnp.int32(-1), jnp.zeros(()), y, jnp.clip(t + y * h_isqrt, lb, ub))


def _gi_step(pr: _Problem, st: _State) -> tuple[_State, Array, Array]:
    """One Goldfarb-Idnani step: (new state, no violated constraint left, infeasibility certified)."""
    d = st.y.shape[0]
    s = _matvec(pr.G, st.z) - pr.b
    viol = (s < -(pr.tol + ADD_TOL * jnp.max(jnp.abs(st.z)))) & ~st.in_w
    pending = st.q >= 0
    q = jnp.where(pending, st.q, _argmin(jnp.where(viol, s * pr.prio, jnp.inf)))
    solved = ~pending & ~jnp.any(viol)
    # direction raising lambda_q with W's equalities kept: r = K_WW^-1 M_W m_q, dy = m_q - M_W^T r
    oq = jnp.arange(s.shape[0]) == q
    mq = jnp.sum(jnp.where(oq[:, None], pr.G, 0.0), axis=0) * pr.h_isqrt
    v = _matvec(st.n_rows, mq)
    r = jnp.where(st.used, _matvec(st.kinv, v), 0.0)
    dy = mq - jnp.sum(st.n_rows * r[:, None], axis=0)
    schur = jnp.dot(dy, mq)  # Schur complement of K_qq in K_{W+q}: 0 when m_q depends on M_W
    free = ~st.used
    k = _argmin(jnp.where(free, 0.0, 1.0))
    indep = (schur > DEPENDENT_TOL * jnp.dot(mq, mq)) & jnp.any(free)
    safe_schur = jnp.where(indep, schur, 1.0)
    t_full = jnp.where(indep, jnp.maximum(-jnp.sum(jnp.where(oq, s, 0.0)), 0.0) / safe_schur, jnp.inf)
    block = st.used & (r > 1e-13 * jnp.maximum(1.0, jnp.max(jnp.abs(r))))
    ratio = jnp.where(block, st.lam / jnp.where(block, r, 1.0), jnp.inf)
    j = _argmin(ratio)
    e_k, e_j = jnp.arange(d) == k, jnp.arange(d) == j
    ratio_j = jnp.min(ratio)
    infeasible = ~solved & ~indep & ~jnp.any(block)  # Farkas: q cannot be reached with the others kept
    add = t_full <= ratio_j
    tau = jnp.where(infeasible | solved, 0.0, jnp.minimum(t_full, ratio_j))
    lam = jnp.where(st.used, jnp.maximum(st.lam - tau * r, 0.0), 0.0)
    lam_q = st.lam_q + tau
    # add q in free slot k: bordered inverse; drop slot j: rank-one downdate, slot back to identity
    w = r - e_k
    kinv_add = st.kinv + jnp.outer(w, w) / safe_schur - jnp.outer(e_k, e_k)
    col = jnp.sum(jnp.where(e_j[None, :], st.kinv, 0.0), axis=1)
    cj = jnp.sum(jnp.where(e_j, col, 0.0))
    kinv_drop = st.kinv - jnp.outer(col, col) / jnp.where(cj > 0, cj, 1.0)
    kinv_drop = jnp.where(e_j[:, None] | e_j[None, :], jnp.eye(d), kinv_drop)
    n_rows = jnp.where((add & e_k)[:, None], mq, jnp.where((~add & e_j)[:, None], 0.0, st.n_rows))
    lam = jnp.where(add, jnp.where(e_k, lam_q, lam), jnp.where(e_j, 0.0, lam))
    q_next = jnp.where(add, -1, q).astype(jnp.int32)
    lam_q = jnp.where(add, 0.0, lam_q)
    y = jnp.sum(n_rows * lam[:, None], axis=0) + jnp.where(q_next >= 0, lam_q, 0.0) * mq
    new = st._replace(
        it=st.it + 1, slot=jnp.where(add & e_k, q, st.slot), used=jnp.where(add, st.used | e_k, st.used & ~e_j),
        n_rows=n_rows, kinv=jnp.where(add, kinv_add, kinv_drop), lam=lam,
        in_w=jnp.where(jnp.arange(s.shape[0]) == jnp.where(add, q, jnp.sum(jnp.where(e_j, st.slot, 0))), add, st.in_w), q=q_next, lam_q=lam_q, y=y,
        z=pr.t + y * pr.h_isqrt)
    stop = solved | infeasible  # then W and the iterate stay as they are
    return jax.tree.map(lambda old, nw: jnp.where(stop, old, nw), st, new), solved, infeasible


def _finish(pr: _Problem, st: _State, solved: Array) -> _State:
    """Exact multipliers on the final W (iterative refinement of K_WW lambda = beta_W) and the SOLVED check."""
    d = st.y.shape[0]
    Gw = pr.G[st.slot]
    beta = jnp.where(st.used, pr.b[st.slot] - _matvec(Gw, pr.t), 0.0)
    both = st.used[:, None] & st.used[None, :]
    K = jnp.where(both, jnp.sum(st.n_rows[:, None, :] * st.n_rows[None, :, :], axis=-1), jnp.eye(d))
    lam = _matvec(st.kinv, beta)
    for _ in range(2):
        lam = lam + _matvec(st.kinv, beta - _matvec(K, lam))
    lam = jnp.where(st.used, lam, 0.0)
    z = jnp.clip(pr.t + jnp.sum(st.n_rows * lam[:, None], axis=0) * pr.h_isqrt, pr.lb, pr.ub)
    rows_ok = jnp.all(jnp.where(pr.scale > 0, (pr.b - _matvec(pr.G, z)) * pr.scale, 0.0) <= ROW_TOL)
    dual_ok = jnp.all(lam >= -DUAL_TOL * (1.0 + jnp.max(jnp.abs(lam))))
    good = rows_ok & dual_ok & jnp.all(jnp.isfinite(z))
    status = jnp.where(solved, jnp.where(good, QPStatus.SOLVED, QPStatus.FAILED), QPStatus.INFEASIBLE)
    return st._replace(status=status.astype(jnp.int32), z=jnp.where(solved, z, jnp.clip(st.z, pr.lb, pr.ub)))


def active_set_solve(H: Array, c: Array, A: Array, l: Array, lb: Array, ub: Array,
                     warm: Array | None = None, max_iter: int | None = None) -> ActiveSetResult:
    """Solve the QP exactly by the dual active-set method (see the module docstring).

    ``warm`` (p,) bool: rows expected active (e.g. the previous ``active``);
    violated ones are added first, saving the drops of a cold start. The
    start is always the box-clipped target. ``max_iter`` (static, default
    2 (p + 2 d) + 20): running out gives FAILED. INFEASIBLE is certified (a
    violated constraint dependent on W with no multiplier able to leave);
    non-finite or non-diagonal data give FAILED, never NaN.

    The start (pass 0), the steps and the final check run inside one
    ``lax.while_loop`` whose state is one packed buffer: with the library's
    XLA CPU loop option that is one compiled kernel, where each separate
    array op outside it costs ~0.5 us at these sizes.
    """
    p, d = A.shape
    n_c = p + 2 * d
    max_iter = 2 * n_c + 20 if max_iter is None else int(max_iter)

    def body(flat: Array) -> Array:
        st = layout.unpack(flat)

        def advance(st):
            new, solved, infeasible = _gi_step(pr, st)
            new = jax.lax.cond(solved | infeasible, lambda: _finish(pr, new, solved), lambda: new)
            return new._replace(status=jnp.where((new.status < 0) & (new.it >= max_iter),
                                                 QPStatus.FAILED, new.status).astype(jnp.int32))

        return layout.pack(jax.lax.cond(st.it < 0, lambda: _start(pr), lambda: advance(st)))

    pr = _problem(H, c, A, l, lb, ub, warm)
    layout = _Layout(jax.eval_shape(_start, pr))
    start = layout.pack(layout.zeros()._replace(it=jnp.int32(-1), status=jnp.int32(-1)))
    st = layout.unpack(jax.lax.while_loop(lambda f: layout.unpack(f).status < 0, body, start))
    return ActiveSetResult(st.z, st.status, st.it, st.in_w[:p], st.in_w[p:p + d], st.in_w[p + d:])


class _Layout:
    """A pytree of arrays <-> one float64 vector (ints and bools exactly).

    The loop carries the state as one buffer: XLA CPU copies each carried
    array in and out of the loop separately, ~0.5 us apiece at these sizes.
    """

    def __init__(self, shapes):
        leaves, self.treedef = jax.tree.flatten(shapes)
        self.shapes = [(x.shape, x.dtype) for x in leaves]
        self.offsets = np.cumsum([0] + [int(np.prod(sh)) for sh, _ in self.shapes]).tolist()

    def zeros(self):
        return jax.tree.unflatten(self.treedef, [jnp.zeros(sh, dt) for sh, dt in self.shapes])

    def pack(self, tree) -> Array:
        return jnp.concatenate([jnp.ravel(x).astype(jnp.float64) for x in jax.tree.leaves(tree)])

    def unpack(self, flat: Array):
        leaves = [flat[a:b].reshape(sh).astype(dt) for (sh, dt), a, b in zip(self.shapes, self.offsets, self.offsets[1:])]
        return jax.tree.unflatten(self.treedef, leaves)
