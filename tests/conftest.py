import os

os.environ.setdefault("SAFEFILTER_X64", "enable")

import safefilter  # noqa: E402,F401  (import first: applies the XLA CPU option before JAX initialises)
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)


import contextlib  # noqa: E402

import pytest  # noqa: E402


@contextlib.contextmanager
def _xla_compiles():
    """Count XLA compilations inside the block: ``with xla_compiles() as n: ...; assert n[0] == 0``.

    Tests of "no recompile" count compilations rather than read a jitted function's ``_cache_size()``:
    JAX's C++ dispatch cache is a process-wide LRU, so after a few thousand jitted functions (the whole
    suite) an entry can be evicted and the size read 0 although nothing was recompiled.
    """
    count = [0]

    def listener(event, secs, **kw):
        if event.endswith("backend_compile_duration"):
            count[0] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield count
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


@pytest.fixture
def xla_compiles():
    """The compile counter above, as a fixture."""
    return _xla_compiles


@pytest.fixture(scope="session")
def pend():
    """The paper's pendulum (Sec. III-C) with K = [3, 3] and its Lyapunov backup set, built once."""
    from safefilter.apps import pendulum

    return pendulum.make((3.0, 3.0))


@pytest.fixture(scope="session")
def adversarial_inputs():
    """f(n_states, steps, rng) -> (3 n_states, steps, 1) pendulum commands: +max, -max, random bang-bang."""
    import numpy as np

    def make(n_states, steps, rng):
        plus = np.full((n_states, steps, 1), 1.5)
        bang = np.empty((n_states, steps, 1))
        for i in range(n_states):
            k, sign = 0, rng.choice([-1.0, 1.0])
            while k < steps:
                d = rng.integers(10, 100)
                bang[i, k:k + d] = 1.5 * sign
                sign, k = -sign, k + d
        return np.concatenate([plus, -plus, bang])

    return make
