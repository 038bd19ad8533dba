"""vmap with the trials on the **last** axis of every array, loop carries included (issue #12).

``jax.vmap`` puts the batch axis first in every loop carry, and XLA CPU lays
arrays out row-major from there: in a rollout loop each op then runs over a
fast axis that is a state or direction index (2-13 long) and does not
vectorise (BENCHMARKS.md, "Batches of multi-input filters"). A rollout written
by hand with the trials last ran 3.5x faster than mapping over the trials.

:func:`vmap_last` gets that layout for *any* function, without a second
implementation of it: it traces ``fn`` for one trial to a jaxpr and evaluates
the jaxpr on arrays that carry the trials on a trailing axis. Elementwise ops,
reductions, shape ops, ``dot_general`` on small operands and the control flow
(``scan``, ``while``, ``cond``, nested ``jit``, custom derivatives) are
rewritten here so the trailing axis stays trailing; every other primitive is
handed to ``jax.vmap`` of that one primitive (batch axis -1 in and out), which
is correct by construction and costs a transpose. The program computed is the
one traced for a single trial, so a filter's checks, fallbacks and statuses are
the same as for a single call; only the association of floating-point sums
over the trials' own axes can differ.

A ``while`` loop whose predicate differs between trials runs until every trial
has stopped, stopped trials keeping their state (as under ``jax.vmap``); a
``cond`` whose index differs between trials computes the branches some trial
takes (checked when it runs: when all take one, only that one runs) and selects.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

__all__ = ["vmap_last"]

_ELEMENTWISE = frozenset(
    "add sub mul div rem pow max min neg sign floor ceil round is_finite exp exp2 log log1p expm1 tanh "
    "logistic sin cos tan asin acos atan sinh cosh asinh acosh atanh atan2 sqrt rsqrt cbrt integer_pow "
    "square abs select_n clamp eq ne lt le gt ge and or not xor convert_element_type nextafter erf erfc "
    "erf_inv lgamma digamma copy copy_p reduce_precision shift_left shift_right_logical "
    "shift_right_arithmetic population_count".split())
_SAME_AXES = frozenset(  # primitives whose params name axes of the operand(s): unchanged with the trials last
    "reduce_sum reduce_max reduce_min reduce_prod reduce_and reduce_or reduce_xor argmax argmin cumsum "
    "cumprod cummax cummin cumlogsumexp rev split squeeze optimization_barrier".split())
_SMALL_DOT = 4096  # dot_general as multiply + reduce over the trials' axis when its product has at most this many terms


def vmap_last(fn: Callable, in_axes: int | None | Sequence[int | None] = -1) -> Callable:
    """``fn`` over a trailing trial axis: like ``jax.vmap(fn, in_axes, out_axes=-1)``, loop carries trials-last.

    Args:
        fn: A function of one trial (pytrees of arrays in, pytree of arrays out), traceable by JAX.
        in_axes: Per positional argument: -1 (its leaves carry the trials on their last axis) or None
            (shared by all trials); one int/None for all arguments.

    Returns:
        The batched function; every output leaf has the trials on its last axis.

    Raises:
        ValueError: a bad ``in_axes`` entry, no batched argument, or batched leaves of different trial counts.
    """

    def batched(*args):
        axes = in_axes if isinstance(in_axes, (list, tuple)) else (in_axes,) * len(args)
        if len(axes) != len(args):
            raise ValueError(f"in_axes has {len(axes)} entries for {len(args)} arguments")
        leaves, flags, per_trial = [], [], []
        for a, ax in zip(args, axes):
            if ax not in (-1, None):
                raise ValueError(f"in_axes entries must be -1 or None, got {ax!r}")
            for leaf in jax.tree.leaves(a):
                leaf = jnp.asarray(leaf)
                leaves.append(leaf)
                flags.append(ax == -1)
                shape = leaf.shape[:-1] if ax == -1 else leaf.shape
                per_trial.append(jax.ShapeDtypeStruct(shape, leaf.dtype))
        sizes = {leaf.shape[-1] for leaf, b in zip(leaves, flags) if b and leaf.ndim}
        if any(b and leaf.ndim == 0 for leaf, b in zip(leaves, flags)) or len(sizes) != 1:
            raise ValueError(f"batched arguments need one common trailing trial axis, got sizes {sorted(sizes)}")
        (B,) = sizes
        treedef = jax.tree.structure(args)
        closed, out_shape = jax.make_jaxpr(lambda *xs: fn(*jax.tree.unflatten(treedef, xs)),
                                           return_shape=True)(*per_trial)
        outs, out_flags = _eval(closed.jaxpr, closed.consts, leaves, flags, B)
        outs = [o if b else _bcast(o, B) for o, b in zip(outs, out_flags)]
        return jax.tree.unflatten(jax.tree.structure(out_shape), outs)

    return batched


def _bcast(x, B: int):
    """An unbatched value with a trailing trial axis of size B."""
    return _to_full(x, False, tuple(np.shape(x)) + (B,), B)


def _to_full(x, batched: bool, full: tuple, B: int):
    """x (one trial's value, batched or not) broadcast to ``full`` = a trial's shape + (B,); size-1 axes expand."""
    x = jnp.asarray(x)
    if tuple(x.shape) == full:
        return x
    if batched:  # a trial's shape of the same rank as full's (size-1 axes), or a per-trial scalar
        dims = tuple(range(x.ndim - 1)) + (len(full) - 1,)
    else:
        dims = tuple(range(x.ndim))
    return lax.broadcast_in_dim(x, full, dims)


def _read(env, v):
    return (v.val, False) if isinstance(v, jcore.Literal) else env[v]


def _eval(jaxpr, consts, args, flags, B: int):
    """Evaluate ``jaxpr`` on values with a trailing trial axis where ``flags`` is True: (outputs, their flags)."""
    env: dict[Any, tuple[Any, bool]] = {}
    for v, c in zip(jaxpr.constvars, consts):
        env[v] = (c, False)
    for v, a, b in zip(jaxpr.invars, args, flags):
        env[v] = (a, b)
    for eqn in jaxpr.eqns:
        vals, bs = zip(*(_read(env, v) for v in eqn.invars)) if eqn.invars else ((), ())
        if not any(bs):
            out = eqn.primitive.bind(*vals, **eqn.primitive.get_bind_params(eqn.params))
            outs, obs = (list(out), [False] * len(out)) if eqn.primitive.multiple_results else ([out], [False])
        else:
            rule = _RULES.get(eqn.primitive.name)
            res = rule(eqn, list(vals), list(bs), B) if rule is not None else None
            if res is None:
                res = _fallback(eqn, list(vals), list(bs))
            outs, obs = res
            for v, o, b in zip(eqn.outvars, outs, obs):  # a rule's result is one trial's shape + (B,)
                want = tuple(v.aval.shape) + ((B,) if b else ())
                if tuple(np.shape(o)) != want:
                    raise AssertionError(f"vmap_last: {eqn.primitive.name} gave shape {np.shape(o)}, expected {want}")
        for v, o, b in zip(eqn.outvars, outs, obs):
            env[v] = (o, b)
    return [list(t) for t in zip(*(_read(env, v) for v in jaxpr.outvars))] if jaxpr.outvars else ([], [])


def _fallback(eqn, vals, bs):
    """``jax.vmap`` of this one primitive, trials on axis -1 in and out: correct for any primitive."""
    params = eqn.primitive.get_bind_params(eqn.params)
    multiple = eqn.primitive.multiple_results

    def one(*xs):
        out = eqn.primitive.bind(*xs, **params)
        return list(out) if multiple else out

    return _result(eqn, jax.vmap(one, in_axes=[-1 if b else None for b in bs], out_axes=-1)(*vals))


def _result(eqn, out):
    """A batched primitive's (outputs, flags): every output per trial."""
    return (list(out), [True] * len(out)) if eqn.primitive.multiple_results else ([out], [True])


def _all_batched(vals, bs, B: int) -> list:
    """The operands, the shared ones given a trailing trial axis."""
    return [v if b else _bcast(v, B) for v, b in zip(vals, bs)]


# --- rules: each returns (outputs, flags), or None to use the fallback --------------------------------------

def _elementwise(eqn, vals, bs, B):
    full = tuple(np.broadcast_shapes(*(tuple(v.aval.shape) for v in eqn.invars))) + (B,)
    return _result(eqn, eqn.primitive.bind(*(_to_full(v, b, full, B) for v, b in zip(vals, bs)), **eqn.params))


def _same_axes(eqn, vals, bs, B):
    return _result(eqn, eqn.primitive.bind(*_all_batched(vals, bs, B), **eqn.params))


def _broadcast_in_dim(eqn, vals, bs, B):
    if len(vals) != 1:  # dynamic shapes
        return None
    p = eqn.params
    return [lax.broadcast_in_dim(vals[0], tuple(p["shape"]) + (B,),
                                 tuple(p["broadcast_dimensions"]) + (len(p["shape"]),))], [True]


def _reshape(eqn, vals, bs, B):
    p = eqn.params
    if len(vals) != 1 or p.get("dimensions") is not None:
        return None
    return [lax.reshape(vals[0], tuple(p["new_sizes"]) + (B,))], [True]


def _transpose(eqn, vals, bs, B):
    perm = tuple(eqn.params["permutation"])
    return [lax.transpose(vals[0], perm + (len(perm),))], [True]


def _slice(eqn, vals, bs, B):
    p = eqn.params
    strides = None if p["strides"] is None else tuple(p["strides"]) + (1,)
    return [lax.slice(vals[0], tuple(p["start_indices"]) + (0,), tuple(p["limit_indices"]) + (B,), strides)], [True]


def _concatenate(eqn, vals, bs, B):
    return [lax.concatenate(_all_batched(vals, bs, B), eqn.params["dimension"])], [True]


def _stack(eqn, vals, bs, B):
    if eqn.params.get("axis", 0) < 0:
        return None
    return [eqn.primitive.bind(*_all_batched(vals, bs, B), **eqn.params)], [True]


def _pad(eqn, vals, bs, B):
    if bs[1]:
        return None
    config = tuple(eqn.params["padding_config"]) + ((0, 0, 0),)
    return [lax.pad(vals[0], vals[1], config)], [True]


def _dynamic_slice(eqn, vals, bs, B):
    p = eqn.params
    operand, idx, sizes = vals[0], vals[1:], tuple(p["slice_sizes"])
    r = len(sizes)
    if len(idx) != r:  # dynamic shapes
        return None
    if not any(bs[1:]):
        zero = jnp.zeros((), jnp.asarray(idx[0]).dtype) if r else jnp.int32(0)
        return [lax.dynamic_slice(operand, list(idx) + [zero], sizes + (B,))], [True]
    # per-trial starts: a gather with the trials as a batching axis (clamped like dynamic_slice)
    dtype = jnp.result_type(*idx)
    starts = jnp.stack([_to_full(jnp.asarray(i, dtype), b, (B,), B) for i, b in zip(idx, bs[1:])], -1)  # (B, r)
    dn = lax.GatherDimensionNumbers(
        offset_dims=tuple(range(r)), collapsed_slice_dims=(), start_index_map=tuple(range(r)),
        operand_batching_dims=(r,) if bs[0] else (), start_indices_batching_dims=(0,) if bs[0] else ())
    out = lax.gather(operand, starts, dn, sizes + ((1,) if bs[0] else ()), mode=lax.GatherScatterMode.CLIP)
    return [out], [True]


def _dynamic_update_slice(eqn, vals, bs, B):
    if any(bs[2:]):
        return None
    op, upd = _all_batched(vals[:2], bs[:2], B)
    zero = jnp.zeros((), jnp.asarray(vals[2]).dtype) if len(vals) > 2 else jnp.int32(0)
    return [lax.dynamic_update_slice(op, upd, list(vals[2:]) + [zero])], [True]


def _gather(eqn, vals, bs, B):
    """Gathers by static or per-trial indices (JAX's index vector is the indices' last axis)."""
    p = eqn.params
    dn, sizes = p["dimension_numbers"], tuple(p["slice_sizes"])
    rank_out = len(eqn.outvars[0].aval.shape)
    operand, indices = vals
    if not bs[1]:  # the trials' axis of the operand becomes the output's last offset axis
        dn = dn._replace(offset_dims=tuple(dn.offset_dims) + (rank_out,))
        return [eqn.primitive.bind(operand, indices, **{**p, "dimension_numbers": dn,
                                                        "slice_sizes": sizes + (B,)})], [True]
    # per-trial indices: the trials become a batching axis, the last of the output's non-offset axes
    indices = jnp.swapaxes(indices, -1, -2)  # (..., k, B) -> (..., B, k)
    if bs[0]:
        dn = dn._replace(operand_batching_dims=tuple(dn.operand_batching_dims) + (operand.ndim - 1,),
                         start_indices_batching_dims=tuple(dn.start_indices_batching_dims) + (indices.ndim - 2,))
        sizes = sizes + (1,)
    return [eqn.primitive.bind(operand, indices, **{**p, "dimension_numbers": dn, "slice_sizes": sizes})], [True]


def _dot_general(eqn, vals, bs, B):
    """Small products as a broadcast multiply and a sum, every op elementwise over the trailing trials."""
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    lhs, rhs = vals
    ls = lhs.shape[:-1] if bs[0] else lhs.shape
    rs = rhs.shape[:-1] if bs[1] else rhs.shape
    lf = [d for d in range(len(ls)) if d not in lc and d not in lb]
    rf = [d for d in range(len(rs)) if d not in rc and d not in rb]
    terms = int(np.prod([ls[d] for d in (*lb, *lf, *lc)], dtype=np.int64) * np.prod([rs[d] for d in rf], dtype=np.int64))
    if terms > _SMALL_DOT:
        return None
    out_dtype = eqn.params.get("preferred_element_type") or jnp.result_type(lhs.dtype, rhs.dtype)
    lhs, rhs = _all_batched(vals, bs, B)
    nb, nlf, nrf, nc = len(lb), len(lf), len(rf), len(lc)
    # both as (batch dims, lhs free, rhs free, contracting, trials), size-1 axes where one has none
    lt = lax.transpose(lhs, (*lb, *lf, *lc, len(ls)))
    rt = lax.transpose(rhs, (*rb, *rf, *rc, len(rs)))
    shape = ([ls[d] for d in lb] + [ls[d] for d in lf] + [rs[d] for d in rf] + [ls[d] for d in lc] + [B])
    lt = lax.broadcast_in_dim(lt, tuple(shape), (*range(nb + nlf), *range(nb + nlf + nrf, nb + nlf + nrf + nc + 1)))
    rt = lax.broadcast_in_dim(rt, tuple(shape), (*range(nb), *range(nb + nlf, nb + nlf + nrf + nc + 1)))
    prod = lt.astype(out_dtype) * rt.astype(out_dtype)
    out = jnp.sum(prod, axis=tuple(range(nb + nlf + nrf, nb + nlf + nrf + nc))) if nc else prod
    return [out.astype(eqn.outvars[0].aval.dtype)], [True]


def _inner(params) -> tuple[Any, list]:
    """The jaxpr and consts of a call-like primitive's body."""
    for key in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        if key in params:
            j = params[key]
            return (j.jaxpr, list(j.consts)) if hasattr(j, "consts") else (j, [])
    raise KeyError("no inner jaxpr")


def _call(eqn, vals, bs, B):
    """Nested jit, custom_jvp/vjp, remat: evaluated inline (the result is not differentiated here)."""
    jaxpr, consts = _inner(eqn.params)
    return _eval(jaxpr, consts, vals, bs, B)


def _flags_of(closed, in_vals, in_flags, B) -> list[bool]:
    """Output flags of a closed jaxpr on values with these flags (traced abstractly, nothing computed)."""
    box = {}

    def run(*xs):
        outs, fl = _eval(closed.jaxpr, closed.consts, list(xs), in_flags, B)
        box["flags"] = fl
        return outs

    jax.eval_shape(run, *in_vals)
    return list(box["flags"])


def _abstract(v, sliced: bool = False):
    """A ShapeDtypeStruct of a value (``sliced``: one element of its scanned leading axis)."""
    shape, dtype = tuple(np.shape(v)), getattr(v, "dtype", None) or jnp.asarray(v).dtype
    return jax.ShapeDtypeStruct(shape[1:] if sliced else shape, dtype)


def _with_flags(vals, have, want, B):
    """Values broadcast to batched where ``want`` is set and ``have`` is not."""
    return [_bcast(v, B) if w and not h else v for v, h, w in zip(vals, have, want)]


def _scan(eqn, vals, bs, B):
    p = eqn.params
    nc, nk = p["num_consts"], p["num_carry"]
    body = p["jaxpr"]
    consts, init, xs = vals[:nc], vals[nc:nc + nk], vals[nc + nk:]
    cb, kb, xb = bs[:nc], list(bs[nc:nc + nk]), bs[nc + nk:]
    xs_one = [_abstract(x, sliced=True) for x in xs]
    while True:  # carries batched where any iteration makes them so (a fixed point, as jax.vmap)
        init_k = _with_flags(init, bs[nc:nc + nk], kb, B)
        abstract = [_abstract(v) for v in (*consts, *init_k)] + xs_one
        out_flags = _flags_of(body, abstract, list(cb) + kb + list(xb), B)
        new = [a or b for a, b in zip(kb, out_flags[:nk])]
        if new == kb:
            break
        kb = new
    yb = out_flags[nk:]

    def step(carry, x):
        outs, fl = _eval(body.jaxpr, body.consts, list(consts) + list(carry) + list(x), list(cb) + kb + list(xb), B)
        outs = _with_flags(outs, fl, kb + yb, B)
        return outs[:nk], outs[nk:]

    carry, ys = lax.scan(step, init_k, xs, length=p["length"], reverse=p["reverse"], unroll=p["unroll"])
    return list(carry) + list(ys), kb + yb


def _while(eqn, vals, bs, B):
    p = eqn.params
    ncc, nbc = p["cond_nconsts"], p["body_nconsts"]
    cc, bc, init = vals[:ncc], vals[ncc:ncc + nbc], vals[ncc + nbc:]
    ccb, bcb, kb0 = bs[:ncc], bs[ncc:ncc + nbc], list(bs[ncc + nbc:])
    cond, body = p["cond_jaxpr"], p["body_jaxpr"]
    kb = kb0
    while True:
        init_k = _with_flags(init, kb0, kb, B)
        ab = [_abstract(v) for v in init_k]
        (pred_b,) = _flags_of(cond, [_abstract(v) for v in cc] + ab, list(ccb) + kb, B)
        if pred_b:  # trials stop at different rounds: every carry is per trial
            new = [True] * len(kb)
        else:
            fl = _flags_of(body, [_abstract(v) for v in bc] + ab, list(bcb) + kb, B)
            new = [a or b for a, b in zip(kb, fl)]
        if new == kb:
            break
        kb = new
    init_k = _with_flags(init, kb0, kb, B)

    def pred(carry):
        (out,), _ = _eval(cond.jaxpr, cond.consts, list(cc) + list(carry), list(ccb) + kb, B)
        return out

    def advance(carry):
        outs, fl = _eval(body.jaxpr, body.consts, list(bc) + list(carry), list(bcb) + kb, B)
        return _with_flags(outs, fl, kb, B)

    if not pred_b:
        out = lax.while_loop(pred, advance, init_k)
        return list(out), kb

    def body_fn(carry):
        go = pred(carry)  # (B,): the trials still running keep the new state
        new = advance(carry)
        return [lax.select(_to_full(go, True, n.shape, B), n, c) for n, c in zip(new, carry)]

    out = lax.while_loop(lambda c: jnp.any(pred(c)), body_fn, init_k)
    return list(out), kb


def _cond(eqn, vals, bs, B):
    branches = eqn.params["branches"]
    index, ops, ob = vals[0], vals[1:], list(bs[1:])
    abstract = [_abstract(v) for v in ops]
    flags = [_flags_of(br, abstract, ob, B) for br in branches]
    out_b = [any(f) for f in zip(*flags)]

    def branch_fn(br, want):
        return lambda *xs: _with_flags(*_eval(br.jaxpr, br.consts, list(xs), ob, B), want, B)

    if not bs[0]:
        return list(lax.switch(index, [branch_fn(br, out_b) for br in branches], *ops)), out_b
    # per-trial index: each branch runs only if some trial takes it (a cond on "any", so each branch is
    # compiled once), then every trial's own branch is selected (as under jax.vmap, which computes all)
    every = [True] * len(out_b)
    shapes = [tuple(v.aval.shape) + (B,) for v in eqn.outvars]
    dtypes = [v.aval.dtype for v in eqn.outvars]
    outs = []
    for i, br in enumerate(branches):
        run = branch_fn(br, every)
        skip = lambda *xs: [jnp.zeros(sh, dt) for sh, dt in zip(shapes, dtypes)]  # noqa: E731
        outs.append(lax.cond(jnp.any(index == i), run, skip, *ops))
    res = [lax.select_n(_to_full(index, True, sh, B), *o) for sh, o in zip(shapes, zip(*outs))]
    return res, every


_RULES: dict[str, Callable] = {name: _elementwise for name in _ELEMENTWISE}
_RULES.update({name: _same_axes for name in _SAME_AXES})
_RULES.update({
    "broadcast_in_dim": _broadcast_in_dim, "reshape": _reshape, "transpose": _transpose, "slice": _slice,
    "concatenate": _concatenate, "stack": _stack, "pad": _pad, "dynamic_slice": _dynamic_slice,
    "dynamic_update_slice": _dynamic_update_slice, "gather": _gather, "dot_general": _dot_general, "scan": _scan, "while": _while,
    "cond": _cond, "jit": _call, "pjit": _call, "closed_call": _call, "core_call": _call, "remat2": _call,
    "checkpoint": _call, "custom_jvp_call": _call, "custom_vjp_call": _call, "custom_vjp_call_jaxpr": _call,
})
