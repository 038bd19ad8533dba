"""vmap_last: the trials on the last axis of every array gives what jax.vmap gives, control flow included."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.trials_last import vmap_last


def _last(fn, *args, in_axes=-1):
    """vmap_last of fn on batches given trials-first, results moved back to trials-first."""
    axes = in_axes if isinstance(in_axes, (list, tuple)) else (in_axes,) * len(args)
    moved = [jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), a) if ax == -1 else a for a, ax in zip(args, axes)]
    out = jax.jit(vmap_last(fn, in_axes))(*moved)
    return jax.tree.map(lambda o: np.moveaxis(np.asarray(o), -1, 0), out)


def _assert_same(ref, out, atol=1e-13):
    for r, o in zip(jax.tree.leaves(ref), jax.tree.leaves(out), strict=True):
        r, o = np.asarray(r), np.asarray(o)
        assert r.shape == o.shape and r.dtype == o.dtype
        np.testing.assert_allclose(o, r, atol=atol, rtol=0)


def _mixed(x, c):
    """scan (a carry that only becomes per-trial inside), a while loop whose trip count differs per trial, cond
    on a per-trial index (differing, and the same for every trial) and on a shared one, static and per-trial
    gathers, dynamic slices, small and large products, custom_jvp functions, a size-1 broadcast, reductions and
    an argmax."""

    def body(carry, k):
        z, acc = carry
        z = z + 0.1 * jnp.tanh(jnp.eye(3) @ z) * c + jnp.stack([z[0], z[1], 1.0]) * 0.01
        acc = acc + jnp.sum(z) * k  # starts shared (0.0), becomes per trial
        return (z, acc), (jnp.max(z), z[jnp.array([2, 0])])

    (z, acc), (mx, g) = jax.lax.scan(body, (x, 0.0), jnp.arange(5.0))
    n = jnp.floor(jnp.abs(z[1]) * 3) % 4  # 0..3 rounds, per trial
    i, w = jax.lax.while_loop(lambda s: s[0] < n, lambda s: (s[0] + 1, s[1] * 1.1 + 0.1), (0.0, z))
    q = jax.lax.cond(z[0] > 0, lambda: z * 2, lambda: -z)
    r = jax.lax.cond(c > 1, lambda: z + 1, lambda: z - 1)  # shared index
    same = jax.lax.cond(z[0] > -1e9, lambda: z * 3, lambda: z)  # per-trial index, the same for every trial
    sel = jnp.argmax(z)
    picked = z[sel]  # per-trial gather
    table = jnp.arange(12.0).reshape(4, 3)
    row = jax.lax.dynamic_slice(table, (n.astype(jnp.int32), jnp.int32(0)), (1, 3))  # per-trial start, shared operand
    win = jax.lax.dynamic_slice(jnp.concatenate([z, z]), (sel,), (2,))  # per-trial start and operand
    big = jnp.outer(z, jnp.ones(2000)) @ jnp.ones(2000)  # a product too large for the broadcast rule
    soft = jax.nn.softplus(z) + jax.nn.relu(z - 0.5)  # custom_jvp
    bc = (z[None, :] * jnp.ones((4, 1))).sum(0)  # size-1 axes broadcast inside an elementwise op
    return dict(z=z, acc=acc, mx=mx, g=g, i=i, w=w, q=q, r=r, same=same, sel=sel, picked=picked, row=row, win=win,
                big=big, soft=soft, bc=bc)


def test_mixed_program_matches_vmap():
    X = np.random.default_rng(0).normal(size=(9, 3))
    for c in (0.5, 2.0):
        ref = jax.jit(jax.vmap(_mixed, in_axes=(0, None)))(X, c)
        out = _last(_mixed, X, c, in_axes=(-1, None))
        _assert_same(ref, out, atol=1e-9)  # the large product sums in another order
        assert len(set(np.asarray(out["i"]).tolist())) > 1  # the loop's trip count differed between trials


def test_shared_outputs_are_broadcast_and_bad_axes_raise():
    out = jax.jit(vmap_last(lambda x, y: (x * 2, y + 1), (-1, None)))(jnp.ones((3, 5)), jnp.ones(2))
    assert out[0].shape == (3, 5) and out[1].shape == (2, 5)
    with pytest.raises(ValueError, match="-1 or None"):
        vmap_last(lambda x: x, 0)(jnp.ones((3, 5)))
    with pytest.raises(ValueError, match="common trailing trial axis"):
        vmap_last(lambda x, y: x + y)(jnp.ones((3, 5)), jnp.ones((3, 4)))
    with pytest.raises(ValueError, match="entries"):
        vmap_last(lambda x, y: x, (-1,))(jnp.ones(3), jnp.ones(3))
    from test_enumerate import _filter

    f = _filter(2, "auto")
    with pytest.raises(ValueError, match="mode must be"):
        sf.simulate_batch(f.system, f, np.zeros((2, 4)), np.zeros((2, 3, 2)), 0.01, mode="trials")


def test_filter_paths_and_injected_faults_equal_single_calls():
    """The trials-last batch of filt.step (sim.batch_mode 'last') gives each trial what a single call gives, on
    every path: the enumeration QP and the active-set QP, relaxed answers, a NaN region in the rows
    (FALLBACK_NONFINITE), a solver that does not converge (FALLBACK_SOLVER) and one that lies (caught by the
    check of every row): same input to 1e-9, same status, same QP rounds."""
    from test_enumerate import _filter

    from safefilter.qp import QPResult, QPStatus
    from safefilter.qp.base import EnumerationBackend

    class Liar(EnumerationBackend):  # "SOLVED" with the box-clipped target, wrong whenever a row is active
        def solve_unit(self, H, c, A, l, lb, ub, checked):
            return QPResult(jnp.clip(-c, lb, ub), jnp.int32(QPStatus.SOLVED), jnp.int32(1))

    rng = np.random.default_rng(3)
    X = np.r_[np.c_[rng.uniform(-1.35, 1.35, (24, 2)), rng.uniform(-1, 1, (24, 2))],
              [[1.45, 0.0, 0.1, 0.0], [1.2, 0.0, 0.6, 0.0]]]  # the last two: NaN rows (x_1 > 1.4 on the rollout)
    U = rng.uniform(-1, 1, (len(X), 2))
    seen = set()
    for name, kw in (("enumerate", {}), ("active_set", {"qp": "active_set"}), ("relaxed", {"relax": 100.0}),
                     ("stuck", {"qp": EnumerationBackend(k=1, rounds=1)}), ("liar", {"qp": Liar()})):
        f = _filter(2, kw.pop("qp", "auto"), **kw)
        u_b, info_b = _last(f.step, X, U)
        for i, (x, ud) in enumerate(zip(X, U)):
            u, info = f(x, ud)
            assert int(info_b.status[i]) == int(info.status), (name, i, info.status_name)
            assert int(info_b.qp_iterations[i]) == int(info.qp_iterations), (name, i)
            np.testing.assert_allclose(u_b[i], u, atol=1e-9, err_msg=f"{name} {i}")
            seen.add((name, int(info.status)))
        assert np.all(np.isfinite(u_b))
    S = sf.FilterStatus
    assert {("enumerate", S.OK), ("enumerate", S.FALLBACK_NONFINITE), ("relaxed", S.RELAXED),
            ("stuck", S.FALLBACK_SOLVER), ("liar", S.FALLBACK_SOLVER), ("active_set", S.OK)} <= seen, seen


def test_large_batches_run_in_padded_blocks(monkeypatch):
    """sim.batched(mode='last') splits a batch into blocks of TRIALS_LAST_CHUNK trials (the last block padded
    with copies of the last trial): the same results as one vmap, shared arguments passed to every block."""
    from safefilter import sim

    monkeypatch.setattr(sim, "TRIALS_LAST_CHUNK", 4)

    class Filt:  # an in-JAX multi-input QP filter, as batch_mode sees it
        qp = object()

    def fn(x, y, c):
        z = jax.lax.while_loop(lambda s: s[0] < jnp.abs(x[0]) * 3, lambda s: (s[0] + 1, s[1] * 0.9), (0.0, x))[1]
        return jnp.sin(z) * c + jnp.sum(y), (x * 2, jnp.sum(y, axis=0))

    X, Y = np.random.default_rng(0).normal(size=(11, 3)), np.random.default_rng(1).normal(size=(11, 2, 2))
    ref = jax.vmap(fn, in_axes=(0, 0, None))(X, Y, 2.0)
    for B in (3, 8, 11):  # one block, whole blocks, a padded last block
        out = jax.jit(sim.batched(fn, Filt(), (0, 0, None), "last"))(X[:B], Y[:B], 2.0)
        _assert_same(jax.tree.map(lambda r: r[:B], ref), out, atol=1e-12)
