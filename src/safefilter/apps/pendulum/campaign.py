"""The pendulum's verification-campaign setup (safefilter verify pendulum)."""

from __future__ import annotations

from ...verify.campaign import CampaignSetup, sbi_sampler
from .model import make, plant

HORIZON = 5.0
DT = 0.01
PARAM_NAMES = ("gravity", "input_gain")


def setup(horizon: float = HORIZON, dt: float = DT, margin: float = 1e-3, **filter_kw) -> CampaignSetup:
    """Pendulum (Sec. III-C); plant parameters: gravity term a and input gain b in
    theta'' = a sin(theta) + b u (model.rhs)."""
    p = make()
    filt = p.filter(horizon, dt, **filter_kw)
    sample = sbi_sampler(p.system, p.safety, p.backup, p.backup_set, horizon, dt, p.safety.lower, p.safety.upper,
                         margin)
    return CampaignSetup("pendulum", p.system, filt, plant, len(PARAM_NAMES), sample, PARAM_NAMES,
                         {"horizon": horizon, "dt": dt, "safety": p.safety})
