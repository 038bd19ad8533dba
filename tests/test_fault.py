"""The non-raising wrapper for deployed loops: invalid input -> backup law, status FAULT_INPUT."""

import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf


@pytest.fixture(scope="module")
def filt(pend):
    return pend.filter(1.0, 0.01)


def test_default_raises_on_nonfinite_input(filt):
    with pytest.raises(ValueError, match="NaN or inf"):
        filt(np.array([0.5, 0.2]), np.array([np.nan]))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_fault_tolerant_nonfinite_u_des_gives_the_backup_law(pend, filt, bad):
    ft = sf.FaultTolerant(filt)
    x = np.array([0.5, 0.2])
    u, info = ft(x, np.array([bad]))
    assert info.status == sf.FilterStatus.FAULT_INPUT and info.fell_back
    assert u[0] == pytest.approx(float(pend.backup(jnp.asarray(x))[0]))


def test_fault_tolerant_bad_state_uses_the_last_valid_state(pend, filt):
    ft = sf.FaultTolerant(filt)
    u0, info0 = ft(np.array([np.nan, 0.0]), np.array([0.0]))  # nothing valid yet: centre of U
    assert info0.status == sf.FilterStatus.FAULT_INPUT and u0[0] == 0.0
    x = np.array([1.0, -0.5])
    u1, info1 = ft(x, np.array([0.3]))
    assert info1.status != sf.FilterStatus.FAULT_INPUT
    for bad in (np.array([np.inf, 0.0]), np.array([1.0, 2.0, 3.0]), "garbage"):
        u, info = ft(bad, np.array([0.3]))
        assert info.status == sf.FilterStatus.FAULT_INPUT
        assert u[0] == pytest.approx(float(pend.backup(jnp.asarray(x))[0]))
        assert np.isfinite(u).all() and abs(u[0]) <= 1.5
