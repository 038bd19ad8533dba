"""Verification campaigns: try to break a filter with adversarial commands, noise, delay and model
mismatch, in batched closed-loop simulations (see docs/verification.md).

The apps' setups are the registry's (``safefilter.apps.registry.get(name).setup``); the old names
``pendulum_setup`` / ``segway_setup`` (any ``<app>_setup``) still resolve, through the registry."""

from .campaign import (ADVERSARIES, FEEDBACK, CampaignResult, CampaignSetup, Scene, as_setup, replay, run_campaign,
                       sbi_sampler)
from .cli import add_parser, cmd_verify

__all__ = ["ADVERSARIES", "FEEDBACK", "CampaignResult", "CampaignSetup", "Scene", "as_setup", "sbi_sampler", "run_campaign", "replay",
           "add_parser", "cmd_verify"]


def __getattr__(name: str):
    """``<app>_setup``: the registered app's campaign-setup factory (backwards compatibility)."""
    if name.endswith("_setup"):
        from ..apps import registry

        if name[:-len("_setup")] in registry.names(with_setup=True):
            return registry.get(name[:-len("_setup")]).setup
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
