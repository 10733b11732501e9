"""The push expert: a policy that sees its pushing hand drives the pushes of a stage's best candidate.

Why: without its hand a cloned policy cannot tell "in the drawer" from "behind the handle" on a push, and the
stage's policies closed lh2's drawer in none of the test episodes that reached it. A policy trained with the
pushing hand in its VA frame (`TCAConfig.push_hands`) closed it in 44 of 52, but was worse at the steps before
the push, and a whole stage trained with the hand averaged lower (docs/experiments.md, "The whole stage with
the hand"). Routed by plan step (`TCAEnsemble`'s "by_step"), each does the steps it is good at: the expert
drives an arm while the arm is on a push, the best candidate every other step and the other arm.

A push of an object the hand carries (lh3's cup, set down and slid to the person) is the expert's too: the
stage's policies, which see the hand only through the cup, held it in the air (1 push in the 73 test episodes
that reached it), and an expert labelled from where its hand is (`CarryStroke`) and blind to what the push does
not depend on (`push_expert_ignored`: the kettle, every orientation, the clocks) pushed it in 56 of the 100
validation episodes (docs/experiments.md, "lh3's cup push: the push expert")."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

from maptca.policy.ensemble import TCAEnsemble
from maptca.policy.features import push_rows
from maptca.policy.runtime import PolicyEnvSpec
from maptca.policy.tca import TCAPolicy
from maptca.sim.robot import ARMS
from maptca.train.dagger import DAggerConfig
from maptca.train.selection import score_on_revalidation

log = logging.getLogger(__name__)

BEST, EXPERT = 0, 1   # the routed ensemble's members


def push_routes(pa_steps: Sequence, max_plan_steps: int) -> tuple[list[int], list[int]]:
    """A "by_step" `TCAEnsemble`'s routes and row arms for members (best candidate, push expert) on a plan
    (the env's `PAStep`s): the expert on each push (`push_rows`), the best candidate on every other row
    and on the padding."""
    if len(pa_steps) > max_plan_steps:
        raise ValueError(f"push_routes: the plan has {len(pa_steps)} steps, more than max_plan_steps "
                         f"{max_plan_steps}")
    pushes = {row for rows in push_rows(pa_steps) for row in rows}
    pad = max_plan_steps - len(pa_steps)
    routes = [EXPERT if i in pushes else BEST for i in range(len(pa_steps))] + [BEST] * pad
    return routes, [ARMS.index(s.arm) for s in pa_steps] + [0] * pad


def validate_push_expert(best: TCAPolicy, expert: TCAPolicy, pa_steps: Sequence, spec: PolicyEnvSpec,
                         dagger: DAggerConfig, cache_dir: Path | None = None, num_workers: int | None = None
                         ) -> tuple[TCAEnsemble, float]:
    """The routed ensemble of `best` and `expert` (`push_routes`) and its average PA success on the
    re-validation's scenes (the validation's and the more ones, as `revalidate_top` scores `best` on); `spec`:
    the env of the plain policies (the ensemble runs it with the pushing hands in its frame)."""
    routes, row_arms = push_routes(pa_steps, best.config.max_plan_steps)
    routed = TCAEnsemble([best, expert], "by_step", routes, row_arms)
    score = score_on_revalidation(routed, spec, dagger, cache_dir, num_workers)
    log.info("Push expert on the pushes of the best candidate: %.3f", score)
    return routed, score
