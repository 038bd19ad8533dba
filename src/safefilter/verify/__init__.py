"""Verification campaigns: try to break a filter with adversarial commands, noise, delay and model
mismatch, in batched closed-loop simulations (see docs/verification.md)."""

from .campaign import (ADVERSARIES, CampaignResult, CampaignSetup, as_setup, pendulum_setup, replay,
                       run_campaign, sbi_sampler, segway_setup)
from .cli import add_parser, cmd_verify

__all__ = ["ADVERSARIES", "CampaignResult", "CampaignSetup", "as_setup", "pendulum_setup", "segway_setup",
           "sbi_sampler", "run_campaign", "replay", "add_parser", "cmd_verify"]
