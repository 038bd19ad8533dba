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
