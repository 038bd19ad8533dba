"""Construction's batch evaluations (batch.py, issue #11 construction cost): chunked results equal one vmap,
a function given again reuses its compiled program, and building an app filter compiles a handful of programs."""

import jax
import jax.numpy as jnp
import numpy as np

import safefilter as sf
from safefilter import batch

COMPILE = "/jax/core/compile/backend_compile_duration"


def _fn(x):
    return jnp.sum(jnp.sin(x)), jnp.cos(x)


def test_batch_map_and_max_equal_one_vmap_for_any_row_count():
    rng = np.random.default_rng(0)
    for rows in (1, 7, 64, 65, 300):
        X = rng.standard_normal((rows, 3))
        ref = [np.asarray(a) for a in jax.jit(jax.vmap(_fn))(X)]
        got = batch.batch_map(_fn, X, chunk=64)
        for a, b in zip(got, ref):
            assert a.shape == b.shape
            np.testing.assert_allclose(a, b, rtol=1e-15, atol=0)
        for a, b in zip(batch.batch_max(_fn, X, chunk=64), got):
            np.testing.assert_array_equal(a, b.max(axis=0))  # the padding repeats a row: the max is exact


def test_batch_map_of_no_rows_is_empty_and_max_propagates_nan():
    s, c = batch.batch_map(_fn, np.zeros((0, 3)))
    assert s.shape == (0,) and c.shape == (0, 3)
    X = np.zeros((10, 3))
    X[4, 1] = np.nan
    assert np.isnan(batch.batch_max(_fn, X)[0])


def test_a_function_given_again_reuses_its_program(xla_compiles):
    box = sf.Box([-1.0, -1.0], [1.0, 1.0])
    batch.batch_map(box.h, np.zeros((10, 2)))
    with xla_compiles() as n:
        for rows in (10, 2000, 5000):  # every call pads to whole chunks: one shape
            batch.batch_map(box.h, np.zeros((rows, 2)))  # a bound method: a new object at every access
    assert n[0] == 0
    assert batch._mapper(box.h) is batch._mapper(box.h)
    assert batch.h_extent(box) is batch.h_extent(box)
    assert batch.h_extent(box) is not batch.h_extent(sf.Box([-1.0, -1.0], [1.0, 1.0]))
    m, size = batch.batch_map(batch.h_extent(box), np.array([[0.5, 0.0], [2.0, 0.0]]))
    np.testing.assert_array_equal(m, [0.5, -1.0])
    np.testing.assert_array_equal(size, [1.5, 3.0])


def test_building_the_pendulum_filter_compiles_a_handful_of_programs(pend):
    events = []

    def listener(event, duration, **kwargs):
        if event == COMPILE:
            events.append(kwargs.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        filt = sf.ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set, 5.0, 0.01)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    # 44 before (one per eager op, per sample set, per margin); now the safety and backup sets' extents, the
    # backup law, the invariance rollouts and one program for L_phi and the rates (fewer when already compiled)
    assert len(events) <= 6, events
    assert np.all(filt.epsilon > 0)
