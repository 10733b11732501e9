"""Which of DAgger's trained policies (`maptca.train.dagger.train_with_corrections`) a stage keeps: the best on
validation scenes, the best few scored again on more of them, and ensembles of those.

A retrained policy can still come out worse than BC: closed-loop success swings between trainings (lh3's
grasps fell to 0.48 in one retraining, from 1.0), so the policy of every round, BC's included, is run on
`DAggerConfig.val_episodes` validation scenes and the best one is kept (`select_round`; DAgger's "best policy
on validation", Ross et al. 2011). The validation scenes are neither the evaluation's nor any round's."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from maptca.eval.cache import policy_digest
from maptca.eval.rollout import best_on_validation, evaluate_policy
from maptca.policy.ensemble import TCAEnsemble
from maptca.policy.runtime import PolicyEnvSpec
from maptca.policy.tca import TCAPolicy
from maptca.train.dagger import DAggerConfig

log = logging.getLogger(__name__)


def select_round(policies: Sequence[TCAPolicy], spec: PolicyEnvSpec, dagger: DAggerConfig,
                 cache_dir: Path | None = None, num_workers: int | None = None,
                 scored: Sequence[float] = ()) -> tuple[int, list[float]]:
    """The index of the policy (of `train_with_corrections`'s) with the highest average PA success on the
    validation scenes, the earliest of a tie (BC, then the chains in `DAggerConfig.chains`' order: the oracles
    in `DAggerConfig.oracles`' order, the capped chains, with fewer corrections, first), and every policy's score; the
    last policy, and no scores, with `val_episodes` 0. `scored`: the scores of the first policies, already
    validated (only the rest run)."""
    if not dagger.val_episodes or len(policies) == 1:
        return len(policies) - 1, []
    scores = list(scored) + best_on_validation(policies[len(scored):], spec, dagger.val_seeds, dagger.num_envs,
                                               num_workers, cache_dir)[1]
    best = int(np.argmax(scores))
    log.info("DAgger validation (%d scenes): average PA success %s; policy %d kept", dagger.val_episodes,
             " / ".join(f"{s:.3f}" for s in scores), best)
    return best, scores


def revalidate_top(policies: Sequence[TCAPolicy], scores: Sequence[float], spec: PolicyEnvSpec,
                   dagger: DAggerConfig, cache_dir: Path | None = None, num_workers: int | None = None
                   ) -> tuple[int, dict[int, float]]:
    """The best of the `dagger.val_top` best candidates on the validation scenes (`scores`, distinct weights
    only) on those and `dagger.more_val_seeds` together, and those candidates' scores on all of them (index ->
    average PA success, weighted by scenes); the earliest of a tie.

    Why: the best of 9-11 candidates on 25 scenes is partly the luckiest, since one candidate's score there has
    a standard error of 0.03-0.05 and the candidates differ by about as much; scored on 100 scenes the first
    three are ranked about twice as finely (docs/experiments.md, "Re-validating the best candidates")."""
    top, seen = [], set()
    for i in sorted(range(len(scores)), key=lambda i: (-scores[i], i)):
        digest = policy_digest(policies[i])   # a chain that trained nothing new has its parent's weights
        if digest not in seen:
            seen.add(digest)
            top.append(i)
        if len(top) == dagger.val_top:
            break
    more = best_on_validation([policies[i] for i in top], spec, dagger.more_val_seeds, dagger.num_envs,
                              num_workers, cache_dir)[1]
    n, m = dagger.val_episodes, dagger.val_more_episodes
    pooled = {i: (n * scores[i] + m * s) / (n + m) for i, s in zip(top, more)}
    best = max(top, key=lambda i: (pooled[i], -i))
    log.info("DAgger re-validation (%d more scenes) of policies %s: %s; policy %d kept", m, top,
             " / ".join(f"{pooled[i]:.3f}" for i in top), best)
    return best, pooled


def validate_ensembles(policies: Sequence[TCAPolicy], pooled: dict[int, float], spec: PolicyEnvSpec,
                       dagger: DAggerConfig, cache_dir: Path | None = None, num_workers: int | None = None
                       ) -> list[tuple[list[int], TCAEnsemble, float]]:
    """For each of `dagger.val_ensemble_sizes` k, the ensemble of the k best re-validated candidates (`pooled`,
    from `revalidate_top`: index -> score) and its score on the same scenes (the validation's and the more ones): a
    list of (member indices, ensemble, score), the sizes that `pooled` has enough candidates for.

    Why: two candidates of one task err on different scenes, and their combined commands can damp what either
    does alone (lh4: 0.569 and 0.524 on 100 test scenes, the pair 0.620), though not for the best three of a
    whole stage, which each time a step their own way (docs/experiments.md, "Ensembles of candidates"). The
    candidates' own scores include the 25 scenes they were picked on, so an ensemble has to beat a score that
    runs high."""
    ranked = sorted(pooled, key=lambda i: (-pooled[i], i))
    out = []
    for k in dagger.val_ensemble_sizes:
        if k > len(ranked):
            log.info("DAgger ensembles: %d re-validated candidates, too few for an ensemble of %d", len(ranked), k)
            continue
        members = ranked[:k]
        ensemble = TCAEnsemble([policies[i] for i in members], dagger.val_ensemble_combine)
        score = score_on_revalidation(ensemble, spec, dagger, cache_dir, num_workers)
        log.info("DAgger ensemble of policies %s: %.3f, the best of them alone %.3f", members, score,
                 pooled[members[0]])
        out.append((members, ensemble, score))
    return out


def score_on_revalidation(policy, spec: PolicyEnvSpec, dagger: DAggerConfig, cache_dir: Path | None = None,
                          num_workers: int | None = None) -> float:
    """`policy`'s average PA success on the scenes `revalidate_top`'s scores are pooled over (the validation's
    and the more ones), in the env of its own VA (`PolicyEnvSpec.with_va`): what a policy built from the
    re-validated candidates must beat them on."""
    seeds = list(dagger.val_seeds) + list(dagger.more_val_seeds)
    return evaluate_policy(policy, spec.with_va(policy.config), seeds, num_envs=dagger.num_envs,
                           num_workers=num_workers, progress=False, cache_dir=cache_dir).average_pa_success()
