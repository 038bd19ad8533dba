import os

os.environ.setdefault("SAFEFILTER_X64", "enable")

import safefilter  # noqa: E402,F401  (import first: applies the XLA CPU option before JAX initialises)
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)


import pytest  # noqa: E402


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
