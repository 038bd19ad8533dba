"""Closed-loop safety of the multi-input implicit filter (21) on its default QP (KKT enumeration, issue #12):
2- and 3-input point masses among round obstacles (safefilter.verify.examples, the systems of
benchmarks/multi_input_campaign.py), initial states inside the SBI, adversarial commands, 20 s at dt = 0.01.

The short version of the 10^4-trial campaigns in BENCHMARKS.md: a few trials per adversary, one mapped
batch (``run_campaign`` over ``filt.step``)."""

import numpy as np
import pytest

from safefilter import FilterStatus
from safefilter.verify.campaign import run_campaign, sbi_sampler
from safefilter.verify.examples import point_mass

DURATION, DT = 20.0, 0.01
TOL = 1e-6  # a violation: min_i h_i(x) < -TOL at any step of any trial
ADVERSARIES = ("max", "min", "bangbang")  # max / min: every input at its bound; bang-bang: each input switching
ALLOWED = {FilterStatus.OK.name, FilterStatus.FALLBACK_INFEASIBLE.name}  # an exact solver never fails its check


@pytest.mark.parametrize("k", (2, 3))
def test_adversarial_closed_loops_from_the_sbi_stay_safe_for_20_s(k):
    """From states inside the SBI, under max, min and bang-bang of each input for 20 s: min h >= -1e-6 over every
    step, every output finite and inside U, the statuses only OK or FALLBACK_INFEASIBLE (reported) and the QP
    really active (the filter changes most commands)."""
    system, filt, (safety, backup, bset, lo, hi) = point_mass(k)
    assert filt.qp.name == "enumerate" and filt.step is not None  # the default QP path for m = 2, 3
    sampler = sbi_sampler(system, safety, backup, bset, filt.horizon, filt.dt, lo, hi, chunk=256)
    trials = 2 * len(ADVERSARIES)
    res = run_campaign((system, filt, sampler), trials=trials, duration=DURATION, dt=DT, adversaries=ADVERSARIES,
                       chunk=trials, progress=False, tol=TOL, worst=False, seed=k)
    steps = int(round(DURATION / DT))
    print(f"\n{k}-input: {res.summary()}")
    assert res.settings["steps"] == steps and res.trials == trials
    assert res.violations == 0 and res.min_h >= -TOL, (res.min_h, res.min_h_by_adversary)
    assert np.all(np.isfinite(res.min_h_per_trial))
    assert res.bad_outputs == 0  # every output finite and inside U
    assert sum(res.status_counts.values()) == trials * steps, res.status_counts
    assert set(res.status_counts) <= ALLOWED, res.status_counts
    assert res.status_counts.get(FilterStatus.OK.name, 0) > 0.5 * trials * steps, res.status_counts
    assert res.intervention_fraction > 0.5, res.intervention_fraction  # the filter, not u_des, keeps it safe
