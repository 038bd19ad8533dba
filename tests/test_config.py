"""Process-level settings applied at import: the XLA CPU loop option and synchronous CPU dispatch."""

import os
import subprocess
import sys

import pytest

PROBE = "import safefilter as sf; print(sf.xla_tuning_status().split()[0], sf.sync_dispatch())"


def _run(code, **env):
    e = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "SAFEFILTER_XLA_TUNING",
                                                           "SAFEFILTER_SYNC_DISPATCH")}
    out = subprocess.run([sys.executable, "-c", code], env=e | env, capture_output=True, text=True, check=True)
    return out.stdout.split()


@pytest.mark.parametrize("env, expect", [
    ({}, ["on", "True"]),
    ({"SAFEFILTER_SYNC_DISPATCH": "0"}, ["on", "False"]),
    ({"SAFEFILTER_XLA_TUNING": "0"}, ["off", "True"]),
])
def test_settings_applied_at_import_unless_opted_out(env, expect):
    assert _run(PROBE, **env) == expect


def test_nothing_changes_when_jax_was_initialised_first():
    code = "import jax.numpy as jnp; jnp.zeros(1).block_until_ready(); " + PROBE
    assert _run(code) == ["off", "False"]
