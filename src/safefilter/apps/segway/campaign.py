"""The Segway's verification-campaign setup (safefilter verify segway)."""

from __future__ import annotations

from dataclasses import replace

from ...verify.campaign import CampaignSetup, sbi_sampler
from .model import make, rhs, sampling_domain

HORIZON = 1.0
DT = 0.01
#: Parameters scaled under mismatch: body mass, wheel inertia, motor gain, viscous friction.
MISMATCH = ("mb", "Jw", "K", "mu_v")


def setup(horizon: float = HORIZON, dt: float = DT, margin: float = 1e-3, v_max: float = 1.0,
          w_max: float = 1.0, **filter_kw) -> CampaignSetup:
    """Segway (Sec. VII-A); plant parameters ``MISMATCH`` scaled by theta (model.Params).
    Initial velocities sampled in |v| <= v_max, |psi_dot| <= w_max."""
    seg = make()
    filt = seg.filter(horizon, dt, **filter_kw)
    base = seg.params

    def plant(x, u, theta):
        return rhs(x, u, replace(base, **{k: getattr(base, k) * theta[i] for i, k in enumerate(MISMATCH)}))

    lo, hi = sampling_domain(seg.safety, v_max, w_max)
    sample = sbi_sampler(seg.system, seg.safety, seg.backup, seg.backup_set, horizon, dt, lo, hi, margin)
    return CampaignSetup("segway", seg.system, filt, plant, len(MISMATCH), sample, MISMATCH,
                         {"horizon": horizon, "dt": dt, "safety": seg.safety})
