"""The pendulum's verification-campaign setup (safefilter verify pendulum)."""

from __future__ import annotations


from ...verify.campaign import CampaignSetup, robust_sampler, sbi_sampler
from .model import make, plant

HORIZON = 5.0
DT = 0.01
PARAM_NAMES = ("gravity", "input_gain")
#: State coordinates an additive disturbance acts on (theta'' = ... + d).
DISTURBANCE_CHANNELS = (1,)


def robust_parts(p, mismatch: float = 0.0, disturbance: float = 0.0):
    """(bound, rollout) declared for +-mismatch on (gravity, input_gain) and |d| <= disturbance on theta''."""
    from ... import robust

    return robust.declared(plant, p.system, p.backup, len(PARAM_NAMES), DISTURBANCE_CHANNELS, mismatch, disturbance)


def setup(horizon: float = HORIZON, dt: float = DT, margin: float = 1e-3, robust: dict | None = None,
          **filter_kw) -> CampaignSetup:
    """Pendulum (Sec. III-C); plant parameters: gravity term a and input gain b in
    theta'' = a sin(theta) + b u (model.rhs). ``robust={"mismatch": m}`` or ``{"disturbance": w}``: the
    robust filter (safefilter.robust.robust_filter) built from that declared bound, initial states in
    its robust SBI."""
    p = make()
    meta = {"horizon": horizon, "dt": dt, "safety": p.safety, "disturbance_channels": DISTURBANCE_CHANNELS}
    if robust:
        from ...robust import robust_filter

        bound, rollout = robust_parts(p, **robust)
        filt = robust_filter(p.system, p.safety, p.backup, p.backup_set, bound, horizon, dt, rollout=rollout,
                             **filter_kw)
        sample = robust_sampler(filt, p.safety.lower, p.safety.upper, margin)
        meta["robust"] = str(filt.robust)
    else:
        filt = p.filter(horizon, dt, **filter_kw)
        sample = sbi_sampler(p.system, p.safety, p.backup, p.backup_set, horizon, dt, p.safety.lower,
                             p.safety.upper, margin)
    return CampaignSetup("pendulum", p.system, filt, plant, len(PARAM_NAMES), sample, PARAM_NAMES, meta)


