"""A TCA policy for one LH task, built from its plan and its LH_demo episodes."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from maptca.planner.schema import PlannerReply
from maptca.policy.config import TCAConfig
from maptca.policy.features import plan_token_dim, plan_tokens, step_language
from maptca.policy.tca import TCAPolicy
from maptca.train.demos import DemoEpisode, build_context


def embed_plan(reply: PlannerReply, objects: Sequence[str], embedder) -> np.ndarray:
    """(S, E) Sentence-BERT embeddings of the plan's steps (an `maptca.rag.embedder.Embedder`)."""
    return np.asarray(embedder.encode(step_language(reply, objects)), np.float32)


def build_policy(episodes: list[DemoEpisode], reply: PlannerReply, step_embeddings: np.ndarray,
                 sizes: dict | None = None, noise_mask: np.ndarray | None = None, seed: int = 0) -> TCAPolicy:
    """A fresh TCA policy whose context buffers come from `reply` and the first demo episode, its weights
    initialised from `seed` (the same seed, the same weights; torch's global generator is left as it was).

    Args:
        sizes: `TCAConfig` fields to override (window, d_model, ...); the input dims are set from the data.
        noise_mask: (F,) the VA features BC's input noise applies to; default the episodes' own
            (`VAFeatures.physical_mask`).
    """
    sizes = dict(sizes or {})
    plan = plan_tokens(reply, step_embeddings)
    probe = TCAConfig(va_dim=episodes[0].va.shape[1], demo_token_dim=1, **sizes)
    ctx = build_context(episodes, plan, probe.demo_tokens)
    config = TCAConfig(va_dim=episodes[0].va.shape[1], plan_token_dim=plan_token_dim(step_embeddings.shape[1]),
                       demo_token_dim=ctx.demo_static.shape[1], **sizes)
    # the initial weights are part of what a training's seed fixes: drawn from torch's global generator, two
    # trainings with the same config differed by up to 0.3 in closed-loop PA success on lh1 (README)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return TCAPolicy(config, ctx.va_mean, ctx.va_std, ctx.plan_static, ctx.demo_static, ctx.demo_reward,
                         ctx.action_mean, ctx.action_std, episodes[0].noise_mask if noise_mask is None else noise_mask)
