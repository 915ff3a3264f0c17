"""Policies behind one interface (see base.py), and the factory the settings choose from."""

from __future__ import annotations

import logging

from server.policies.base import Neighbour, Policy, PolicyResult, Query
from server.policies.retrieve_and_play import RetrieveAndPlay
from server.settings import SHIPPED_CHECKPOINT, Settings

log = logging.getLogger("ricl.server")

__all__ = ["Neighbour", "Policy", "PolicyResult", "Query", "RetrieveAndPlay", "make_policy"]


class PolicyConfigError(RuntimeError):
    """The settings ask for a policy that cannot be built (e.g. no checkpoint)."""


def make_policy(settings: Settings) -> tuple[Policy, str]:
    """The policy the settings name, and the image-encoder spec it needs."""
    kind = settings.resolved_policy()
    if kind == "retrieve-and-play":
        if settings.policy is None:
            log.warning(
                "no RICL-VLA checkpoint at %s and RICL_POLICY unset: serving the "
                "retrieve-and-play baseline (set RICL_CHECKPOINT to serve a RICL-VLA)",
                SHIPPED_CHECKPOINT,
            )
        return RetrieveAndPlay(settings.horizon), settings.encoder
    checkpoint = settings.resolved_checkpoint()
    if checkpoint is None:
        raise PolicyConfigError(
            f"RICL_POLICY={kind} needs a checkpoint: set RICL_CHECKPOINT to a directory made by "
            "`python -m model.train`, or use RICL_POLICY=retrieve-and-play"
        )
    from server.policies.ricl import load_policy  # torch model code: only when asked for

    policy = load_policy(
        kind,
        checkpoint,
        settings.interpolation_lambda,
        settings.action_head,
        settings.hide_joints,
        settings.speculative_draft,
        settings.speculative_min_weight,
    )
    return policy, policy.encoder_spec
