"""The BC stage of one LH task, end to end: load LH_demo, build the policy, train it with checkpoints and MLflow
tracking (then DAgger's chains and the choice among them), check it on a fixed seed set, write the artifacts.
The Dagster assets call it; so can a script."""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from maptca.host import host_tags
from maptca.io_utils import atomic_dir
from maptca.policy.config import check_push_options
from maptca.policy.features import (carried_push_rows, free_push_rows, gentle_release_rows, push_expert_ignored,
                                    push_rows, release_containers)
from maptca.policy.runtime import PolicyEnvSpec, va_options
from maptca.tracking import Tracker
from maptca.train.bc import BCConfig, BCResult, run_key, train_bc
from maptca.train.build import build_policy, embed_plan
from maptca.train.checkpoint import save_policy
from maptca.train.dagger import Candidate, DAggerConfig, train_with_corrections
from maptca.train.demos import split_episodes, to_samples
from maptca.train.oracle import KeyposeOracle
from maptca.train.push_expert import validate_push_expert
from maptca.train.selection import revalidate_top, select_round, validate_ensembles
from maptca.train.stages import (CURVES_FILE, METRICS_FILE, MLFLOW_RUN_FILE, POLICY_FILE, STATE_FILE, CheckpointEval,
                                 TaskData, eval_summary, load_demos, mlflow_run_id)
from maptca.viz.plots import plot_curves

log = logging.getLogger(__name__)


@dataclass
class _SeedStage:
    """What one seed of a BC stage trained: its policies and candidates (BC's first), the history of its
    trainings, and its training and held-out samples."""

    policies: list
    candidates: list[Candidate]
    result: BCResult
    train_samples: int
    val_samples: int


@dataclass
class _SeedSetup:
    """One seed's BC inputs: the fresh policy (its sizes), the held-out split and its samples, BC's run key."""

    build: object            # () -> a fresh policy with this seed's initial weights
    policy: object
    train_eps: list
    train: object
    val: object
    inputs: tuple[str, ...]  # what the run keys hash besides the config
    key: str                 # BC's training: no DAgger field changes it

    @classmethod
    def make(cls, data: TaskData, episodes: list, step_embeddings, sizes: dict, config: BCConfig,
             val_fraction: float, code_version: str) -> "_SeedSetup":
        def build():
            return build_policy(episodes, data.reply, step_embeddings, sizes, seed=config.seed)

        policy = build()
        train_eps, val_eps = split_episodes(episodes, val_fraction, config.seed)
        S, W = policy.config.max_plan_steps, policy.config.window
        train = to_samples(train_eps, W, S)
        val = to_samples(val_eps, W, S) if val_eps else train.take(slice(0, 0))
        inputs = (data.fingerprint, json.dumps(policy.config.to_dict()), str(val_fraction), code_version)
        return cls(build, policy, train_eps, train, val, inputs, run_key(config, *inputs))


def _train_seed(setup: _SeedSetup, config: BCConfig, dagger: DAggerConfig, oracles: list, spec: PolicyEnvSpec,
                work_dir: Path, metrics, on_epoch_end) -> _SeedStage:
    """BC at `config.seed`, then `dagger`'s chains with `oracles` (none: BC alone); every training resumes from
    its own state file in `work_dir` under a run key of its inputs."""
    work_dir.mkdir(parents=True, exist_ok=True)
    n_train, n_val = len(setup.train), len(setup.val)
    if not oracles:
        result = train_bc(setup.policy, setup.train, setup.val, config, work_dir / STATE_FILE, setup.key,
                          metrics=metrics, on_epoch_end=on_epoch_end)
        return _SeedStage([setup.policy], [Candidate(0)], result, n_train, n_val)
    chain_keys = {cap: run_key(config, *setup.inputs, json.dumps(dagger.chain_fields(cap)))
                  for cap in dagger.stall_factors}
    policies, candidates, result = train_with_corrections(setup.build, setup.train, setup.val, config, dagger, spec,
                                                          oracles, work_dir, setup.key, chain_keys, metrics=metrics,
                                                          on_epoch_end=on_epoch_end)
    return _SeedStage(policies, candidates, result, n_train, n_val)


def _train_push_expert(data: TaskData, step_embeddings, sizes: dict, config: BCConfig, val_fraction: float,
                       code_version: str, work_dir: Path, metrics, on_epoch_end) -> _SeedStage:
    """BC at `config.seed` on the demos read with the pushing hands (`push_hands`; the releasing hands as `sizes`
    says; on a carried push blind to what no push depends on: `push_expert_sizes`), resumed from its own state
    file in `work_dir`: the push expert (`maptca.train.push_expert`)."""
    episodes, _ = load_demos(data, push_hands=True, release_hands=sizes["release_hands"])
    expert = push_expert_sizes(data.pa_steps, data.bodies, sizes)
    setup = _SeedSetup.make(data, episodes, step_embeddings, expert, config, val_fraction, code_version)
    return _train_seed(setup, config, DAggerConfig(), [], None, work_dir, metrics, on_epoch_end)


def push_expert_sizes(steps, bodies, sizes: dict) -> dict:
    """The push expert's TCA sizes: the candidates' (`sizes`) with the pushing hands, and, on a plan that pushes an
    object it carries, blind to what no push depends on (`push_expert_ignored`). Why only there: the blindness was
    measured on lh3's cup push (0.837 against the candidate's 0.779 on 100 validation scenes); the free-push experts of lh2 and lh4 were measured
    reading everything, and are kept as measured."""
    ignored = push_expert_ignored(steps, bodies) if carried_push_rows(steps) else ()
    return {**sizes, "push_hands": True, "va_ignored": ignored}


def fit_oracles(data: TaskData, train_eps: list, strokes: dict, dagger: DAggerConfig) -> list[KeyposeOracle]:
    """The keypose oracles of `dagger.oracles`, fitted on the training demos (none without DAgger rounds); they
    leave the releases into the containers of `dagger.demo_releases` to the demos (`KeyposeOracle.fit`'s `leave`)."""
    leave = {i for rows in gentle_release_rows(data.pa_steps, dagger.demo_releases) for i in rows}
    return ([KeyposeOracle.fit(train_eps, data.pa_steps, data.bodies, kind, strokes=strokes, leave=leave)
             for kind in dagger.oracles] if dagger.rounds else [])


def reseeded_candidate(candidates: Sequence[Candidate], scores: Sequence[float], chosen: int) -> int:
    """The candidate whose chain the extra seeds train again: the kept one (`chosen`), but where that is BC's, the
    best-validated chain's (the earliest of a tie), whose retraining trains BC at the seed first anyway. Why: a
    BC kept at seed 0 would otherwise leave the extra seeds BC alone to try, though a chain is the more likely to
    move with the seed (lh3 on one machine: every seed-0 chain 0.27-0.39 against BC's 0.498, where another
    machine's best candidate was a seed-2 chain; docs/experiments.md)."""
    chains = [i for i, c in enumerate(candidates) if c.round > 0]
    if candidates[chosen].round > 0 or not chains or not scores:
        return chosen
    return max(chains, key=lambda i: (scores[i], -i))


def run_bc_stage(data: TaskData, sizes: dict, config: BCConfig, val_fraction: float, out_dir: Path, work_dir: Path,
                 tracker: Tracker, tags: dict[str, str], evaluation: CheckpointEval, embedder,
                 on_epoch_end=None, run_name: str = "bc_checkpoint", dagger: DAggerConfig | None = None,
                 extra_seeds: Sequence[int] = (), code_version: str = "") -> dict:
    """BC on LH_demo (then `dagger.rounds` rounds of keypose-oracle corrections, `maptca.train.dagger`): writes
    policy.pt, metrics.json and curves.png to `out_dir` atomically; returns the summary. `run_name`: the MLflow
    run's name, before ``/<partition>``.

    With `extra_seeds`, the candidate the validation keeps at `config.seed` (where that is BC, the best chain:
    `reseeded_candidate`) is trained again from scratch at each of them (its whole chain: the held-out split, BC's
    weights and batches, the DAgger scenes its BC policy drives, the retraining), and the validation then keeps the
    best of all the candidates. A stage's figure moves by about +-0.05 with its seed, and its validation ranks the
    seeds as the test scenes do (lh4's chain at seeds 0 / 1 / 2: validation 0.747 / 0.76 / 0.689, test 0.751 /
    0.80 / 0.707; docs/experiments.md).

    With `dagger.val_top`, the checkpoint is the best of that many best candidates on the validation scenes and
    `dagger.val_more_episodes` more (`revalidate_top`); with `dagger.val_ensemble_sizes` too, an ensemble of the
    best of them (`validate_ensembles`, `TCAEnsemble`) where it scores higher on those scenes; with
    `dagger.val_push_expert`, on a plan with a push, the best candidate with a BC policy that sees its pushing
    hand on the pushes (`maptca.train.push_expert`), where that scores higher.

    `code_version`: the version of the code that trains (the asset's): every training's run key holds it, so a
    training's state is resumed, or a finished one reused, only by the same code; other code trains anew."""
    dagger = dagger or DAggerConfig()
    if extra_seeds and not dagger.val_episodes:
        raise ValueError(f"extra_seeds {list(extra_seeds)!r} need validation scenes to choose among the seeds; "
                         f"got DAggerConfig.val_episodes {dagger.val_episodes!r}")
    if config.seed in extra_seeds or len(set(extra_seeds)) < len(extra_seeds):
        raise ValueError(f"extra_seeds must be distinct and differ from the stage's seed {config.seed}; "
                         f"got {list(extra_seeds)!r}")
    # only a plan with a push has pushing hands to show (`push_rows`), only one with a free push bodies to hide
    # (`free_push_rows`), only the containers a plan releases into have releasing hands (`gentle_release_rows`):
    # the others' policies, and their run keys, stay
    pushes = any(push_rows(data.pa_steps))
    push_hands = pushes and bool(sizes.get("push_hands"))
    hide_pushed = bool(free_push_rows(data.pa_steps)) and bool(sizes.get("hide_pushed"))
    check_push_options(push_hands, hide_pushed)
    released_into = {s.target for s in data.pa_steps if s.pa == "release"}
    release_hands = tuple(c for c in release_containers("release_hands", sizes.get("release_hands"))
                          if c in released_into)
    sizes = {**sizes, "push_hands": push_hands, "hide_pushed": hide_pushed, "release_hands": release_hands}
    episodes, strokes = load_demos(data, push_hands, hide_pushed, release_hands)
    step_embeddings = embed_plan(data.reply, data.objects, embedder)
    first = _SeedSetup.make(data, episodes, step_embeddings, sizes, config, val_fraction, code_version)
    policy_config = first.policy.config
    # the rollouts, validations and check run it
    spec = data.env_spec(policy_config.max_plan_steps, **va_options(policy_config))
    params = {**asdict(config), **{f"tca.{k}": v for k, v in policy_config.to_dict().items()},
              **({f"dagger.{k}": v for k, v in asdict(dagger).items()} if dagger.rounds else {}),
              **({"extra_seeds": list(extra_seeds)} if extra_seeds else {}),
              "val_fraction": val_fraction, "train_episodes": len(first.train_eps),
              "val_episodes": len(episodes) - len(first.train_eps), "horizon": data.horizon}
    oracles = fit_oracles(data, first.train_eps, strokes, dagger)
    # changed DAgger fields or a changed oracle retrain the DAgger rounds (`train_with_corrections`): a new MLflow run
    identities = "|".join(o.identity for o in oracles)
    mlflow_key = f"{first.key}/{json.dumps(dagger.training_fields())}/{identities}" if oracles else first.key
    mlflow_key += f"/seeds{list(extra_seeds)}" if extra_seeds else ""
    work_dir.mkdir(parents=True, exist_ok=True)
    with tracker.run(f"{run_name}/{data.partition}", tags, params, mlflow_run_id(work_dir, mlflow_key)) as run:
        (work_dir / MLFLOW_RUN_FILE).write_text(f"{mlflow_key} {run.run_id}")
        stage = _train_seed(first, config, dagger, oracles, spec, work_dir, run, on_epoch_end)
        policies, candidates = list(stage.policies), list(stage.candidates)
        owners = [stage] * len(policies)   # the seed's stage each policy comes from (its sample counts)
        chosen, val_scores = select_round(policies, spec, dagger, evaluation.cache_dir) if oracles else (0, [])
        history, resumed = list(stage.result.history), stage.result.resumed_from_epoch
        again = reseeded_candidate(candidates, val_scores, chosen)
        for seed in extra_seeds:   # that candidate's chain again, from scratch, at each further seed
            redo, offset, seeded = candidates[again].chain_only(dagger), len(history), replace(config, seed=seed)
            log.info("BC stage %s: %s again at seed %d", data.partition, candidates[again].name, seed)
            setup = _SeedSetup.make(data, episodes, step_embeddings, sizes, seeded, val_fraction, code_version)
            stage = _train_seed(setup, seeded, redo, fit_oracles(data, setup.train_eps, strokes, redo), spec,
                                work_dir / f"seed{seed}", lambda row, epoch, o=offset: run(row, o + epoch),
                                None if on_epoch_end is None else (lambda e, o=offset: on_epoch_end(o + e)))
            policies += stage.policies
            owners += [stage] * len(stage.policies)
            candidates += [replace(c, seed=seed) for c in stage.candidates]
            history += [{**row, "epoch": offset + row["epoch"], "stage_seed": seed} for row in stage.result.history]
            if stage.result.resumed_from_epoch:
                resumed = offset + stage.result.resumed_from_epoch
        if extra_seeds:   # only the new policies run the validation: seed 0's scores stand
            chosen, val_scores = select_round(policies, spec, dagger, evaluation.cache_dir, scored=val_scores)
        pooled: dict[int, float] = {}
        if dagger.val_top and len(val_scores) > 1:   # the checkpoint's choice, on more scenes
            chosen, pooled = revalidate_top(policies, val_scores, spec, dagger, evaluation.cache_dir)
        for i, score in enumerate(val_scores):   # step: the candidate's index (BC 0, then each chain's rounds)
            run({"dagger/val_average_pa_success": score,
                 **({"dagger/val_all_average_pa_success": pooled[i]} if i in pooled else {})}, i)
        policy, kept_name, ensembles = policies[chosen], candidates[chosen].name, {}
        best, single = pooled.get(chosen), chosen   # the best single candidate, whatever an ensemble replaces it by
        for members, ensemble, score in validate_ensembles(policies, pooled, spec, dagger, evaluation.cache_dir):
            name = "ensemble of " + " + ".join(candidates[i].name for i in members)
            ensembles[name] = score
            run({"dagger/val_ensemble_average_pa_success": score}, len(members))   # step: its member count
            if score > best:   # the single candidate's on a tie
                # (chosen: the best member, whose seed's stage gives the summary's sample counts)
                policy, kept_name, best, chosen = ensemble, name, score, members[0]
        push_expert = {}
        if dagger.val_push_expert and pooled and pushes and not (push_hands or hide_pushed):
            offset = len(history)
            log.info("BC stage %s: the push expert (BC with the pushing hands, seed %d)", data.partition, config.seed)
            expert = _train_push_expert(data, step_embeddings, sizes, config, val_fraction, code_version,
                                        work_dir / "push_expert", lambda row, epoch: run(row, offset + epoch),
                                        None if on_epoch_end is None else (lambda e: on_epoch_end(offset + e)))
            history += [{**row, "epoch": offset + row["epoch"], "push_expert": True}
                        for row in expert.result.history]
            routed, score = validate_push_expert(policies[single], expert.policies[0], data.pa_steps, spec, dagger,
                                                 evaluation.cache_dir)
            name = f"{candidates[single].name} + push expert"
            push_expert = {"name": name, "val_pa_success": score}
            run({"dagger/val_push_expert_average_pa_success": score}, 0)
            if score > best:
                policy, kept_name, best, chosen = routed, name, score, single
        result, kept_stage = BCResult(history, resumed), owners[chosen]
        ev = evaluation.run(policy, spec.with_va(policy.config))
        summary = {"method": "bc", "partition": data.partition, "final": result.final, "history": result.history,
                   "eval": eval_summary(ev), "horizon": data.horizon, "train_samples": kept_stage.train_samples,
                   "val_samples": kept_stage.val_samples, "dagger_candidates": [c.name for c in candidates],
                   "dagger_corrections": [c.corrections for c in candidates], "dagger_val_pa_success": val_scores,
                   "dagger_revalidated": {candidates[i].name: score for i, score in pooled.items()},
                   "dagger_ensembles": ensembles, "dagger_push_expert": push_expert, "dagger_kept": kept_name,
                   "dagger_reseeded": candidates[again].name if extra_seeds else None, "params": params,
                   "mlflow_run_id": run.run_id, "resumed_from_epoch": result.resumed_from_epoch, "host": host_tags()}
        run({"eval/average_pa_success": ev.average_pa_success(), "eval/task_success": ev.task_success(),
             "eval/sim_unstable_episodes": ev.unstable_episodes()},
            len(result.history))
        with atomic_dir(out_dir) as tmp:
            save_policy(policy, tmp / POLICY_FILE, {"partition": data.partition, "task": data.task,
                                                    "objects": list(data.objects), "horizon": data.horizon,
                                                    "method": "bc"})
            (tmp / METRICS_FILE).write_text(json.dumps(summary, indent=1))
            plot_curves(result.history, "epoch", ["losses/bc_train_loss", "losses/bc_val_loss"], tmp / CURVES_FILE,
                        f"BC, {run_name} {data.partition}")
        run.log_artifact(out_dir / POLICY_FILE, "checkpoint")
        run.log_artifact(out_dir / CURVES_FILE, "plots")
    return summary

