"""The Segway's verification-campaign setup (safefilter verify segway)."""

from __future__ import annotations

from dataclasses import replace


from ...verify.campaign import CampaignSetup, robust_sampler, sbi_sampler
from .model import ALPHA, ALPHA_B, make, rhs, sampling_domain

HORIZON = 1.0
DT = 0.01
#: Parameters scaled under mismatch: body mass, wheel inertia, motor gain, viscous friction.
MISMATCH = ("mb", "Jw", "K", "mu_v")
#: State coordinates an additive disturbance acts on (v' and psi'' = ... + d).
DISTURBANCE_CHANNELS = (1, 3)


def robust_parts(seg, plant, mismatch: float = 0.0, disturbance: float = 0.0):
    """(bound, rollout) declared for +-mismatch on ``MISMATCH`` or |d| <= disturbance on v', psi''."""
    from ... import robust

    return robust.declared(plant, seg.system, seg.backup, len(MISMATCH), DISTURBANCE_CHANNELS, mismatch, disturbance)


def setup(horizon: float = HORIZON, dt: float = DT, margin: float = 1e-3, v_max: float = 1.0,
          w_max: float = 1.0, robust: dict | None = None, **filter_kw) -> CampaignSetup:
    """Segway (Sec. VII-A); plant parameters ``MISMATCH`` scaled by theta (model.Params).
    Initial velocities sampled in |v| <= v_max, |psi_dot| <= w_max. ``robust={"mismatch": m}`` or
    ``{"disturbance": w}``: the robust filter from that declared bound (class-K gains ALPHA, ALPHA_B as the
    nominal filter's unless given), initial states in its robust SBI."""
    seg = make()
    base = seg.params

    def plant(x, u, theta):
        return rhs(x, u, replace(base, **{k: getattr(base, k) * theta[i] for i, k in enumerate(MISMATCH)}))

    lo, hi = sampling_domain(seg.safety, v_max, w_max)
    meta = {"horizon": horizon, "dt": dt, "safety": seg.safety, "disturbance_channels": DISTURBANCE_CHANNELS}
    if robust:
        from ...robust import robust_filter

        bound, rollout = robust_parts(seg, plant, **robust)
        filter_kw.setdefault("domain", seg.domain)
        filter_kw.setdefault("alpha", ALPHA)  # the nominal filter's class-K gains (#17), docs/robust.md: as safe
        filter_kw.setdefault("alpha_b", ALPHA_B)
        filt = robust_filter(seg.system, seg.safety, seg.backup, seg.backup_set, bound, horizon, dt,
                             rollout=rollout, **filter_kw)
        sample = robust_sampler(filt, lo, hi, margin)
        meta["robust"] = str(filt.robust)
    else:
        filt = seg.filter(horizon, dt, **filter_kw)
        sample = sbi_sampler(seg.system, seg.safety, seg.backup, seg.backup_set, horizon, dt, lo, hi, margin)
    return CampaignSetup("segway", seg.system, filt, plant, len(MISMATCH), sample, MISMATCH, meta)
