import os

os.environ.setdefault("SAFEFILTER_X64", "enable")

import safefilter  # noqa: E402,F401  (import first: applies the XLA CPU option before JAX initialises)
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
