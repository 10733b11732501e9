"""The DA-PPO stage of one LH task, end to end: load the BC checkpoint and the demos, fine-tune with checkpoints
and MLflow tracking, validate against BC's policy, check on a fixed seed set, write the artifacts. The Dagster
assets call it; so can a script."""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict
from pathlib import Path

from maptca.eval.rollout import paired_gain
from maptca.host import host_tags
from maptca.io_utils import atomic_dir
from maptca.policy.runtime import va_options
from maptca.tracking import Tracker
from maptca.train.checkpoint import load_policy, save_policy
from maptca.train.dappo import DAPPOConfig, train_dappo
from maptca.train.demos import to_samples
from maptca.train.stages import (CURVES_FILE, FINETUNED_FILE, METRICS_FILE, MLFLOW_RUN_FILE, POLICY_FILE, STATE_FILE,
                                 CheckpointEval, TaskData, eval_summary, load_demos, mlflow_run_id)
from maptca.viz.plots import plot_curves

log = logging.getLogger(__name__)


def run_dappo_stage(data: TaskData, bc_dir: Path, config: DAPPOConfig, out_dir: Path, work_dir: Path,
                    tracker: Tracker, tags: dict[str, str], evaluation: CheckpointEval,
                    on_iteration_end=None, run_name: str = "dappo_checkpoint",
                    validation: CheckpointEval | None = None, val_margin: float = 1.0, code_version: str = "") -> dict:
    """DA-PPO from the BC policy in `bc_dir`: writes policy.pt, metrics.json and curves.png to `out_dir`.

    With `validation`, the fine-tuned policy and BC's are run on its scenes, and the fine-tuned one is the
    checkpoint only where it validates better than BC's by more than `val_margin` standard errors of the
    per-scene difference (`paired_gain`; 0: by anything): DA-PPO's few iterations move the policy by about one
    evaluation's spread either way, and a gain within the validation's noise is as likely a loss on other
    scenes. lh1 in the graph of 7097ff0: DA-PPO validated 0.915 against 0.905 (a gain of 0.4 standard errors)
    and scored 0.905 against BC's 0.935 on the test scenes. The training is kept either way (its curves, its
    state, and the fine-tuned policy in `FINETUNED_FILE` where BC's is the checkpoint). `code_version`: as for
    `maptca.train.bc_stage.run_bc_stage`, in the training's run key."""
    policy, meta = load_policy(bc_dir / POLICY_FILE, config.device)
    if meta.get("horizon") != data.horizon:
        raise ValueError(f"the BC policy in {bc_dir} was trained for horizon {meta.get('horizon')}, this run uses "
                         f"{data.horizon}: rematerialize bc_checkpoint")
    episodes, _ = load_demos(data, **va_options(policy.config))
    S, W = policy.config.max_plan_steps, policy.config.window
    demos = to_samples(episodes, W, S)
    bc_bytes = (bc_dir / POLICY_FILE).read_bytes()
    key = hashlib.sha256(json.dumps([asdict(config), data.fingerprint, code_version]).encode()
                         + bc_bytes).hexdigest()[:16]
    work_dir.mkdir(parents=True, exist_ok=True)
    spec = data.env_spec(S, **va_options(policy.config))
    params = {**asdict(config), "horizon": data.horizon, "demo_samples": len(demos),
              "bc_checkpoint": str(bc_dir / POLICY_FILE)}
    with tracker.run(f"{run_name}/{data.partition}", tags, params, mlflow_run_id(work_dir, key)) as run:
        (work_dir / MLFLOW_RUN_FILE).write_text(f"{key} {run.run_id}")
        result = train_dappo(policy, spec, demos, config, work_dir / STATE_FILE, key, metrics=run,
                             on_iteration_end=on_iteration_end)
        checkpoint, kept, val_scores, val_gain = policy, "dappo", {}, {}   # policy: the fine-tuned one
        if validation is not None and validation.episodes:
            bc_policy, _ = load_policy(bc_dir / POLICY_FILE, config.device)
            results = [validation.run(p, spec) for p in (bc_policy, policy)]
            val_scores = {name: r.average_pa_success() for name, r in zip(("bc", "dappo"), results)}
            gain, se = paired_gain(*results)
            val_gain = {"gain": gain, "se": se, "margin": val_margin}
            if not gain > val_margin * se:   # BC's on a tie too
                checkpoint, kept = bc_policy, "bc"
            run({"val/average_pa_success_bc": val_scores["bc"], "val/average_pa_success": val_scores["dappo"],
                 "val/gain_se": se}, result.global_step)
            log.info("DA-PPO validation (%d scenes): BC %.3f, DA-PPO %.3f (gain %.3f, standard error %.3f, "
                     "margin %.1f); %s kept", validation.episodes, val_scores["bc"], val_scores["dappo"], gain, se,
                     val_margin, kept)
        ev = evaluation.run(checkpoint, spec)
        finetuned_file = FINETUNED_FILE if kept == "bc" else POLICY_FILE   # its own file beside BC's, or the checkpoint
        policy_files = {POLICY_FILE: checkpoint, finetuned_file: policy}
        final = result.history[-1] if result.history else {}
        summary = {"method": "dappo", "partition": data.partition, "final": final, "history": result.history,
                   "eval": eval_summary(ev), "horizon": data.horizon, "global_step": result.global_step,
                   "val_pa_success": val_scores, "val_gain": val_gain, "kept": kept,
                   "finetuned_policy": finetuned_file, "params": params,
                   "mlflow_run_id": run.run_id, "host": host_tags(),
                   "resumed_from_iteration": result.resumed_from_iteration}
        run({"eval/average_pa_success": ev.average_pa_success(), "eval/task_success": ev.task_success(),
             "eval/sim_unstable_episodes": ev.unstable_episodes()},
            result.global_step)
        with atomic_dir(out_dir) as tmp:
            for name, saved in policy_files.items():
                save_policy(saved, tmp / name, {**meta, "method": "dappo"})
            (tmp / METRICS_FILE).write_text(json.dumps(summary, indent=1))
            plot_curves(result.history, "global_step", ["charts/episodic_return", "charts/pa_success",
                                                         "losses/value_loss", "losses/demo_loss",
                                                         "losses/policy_loss"], tmp / CURVES_FILE,
                        f"DA-PPO, {run_name} {data.partition}")
        for name in policy_files:
            run.log_artifact(out_dir / name, "checkpoint")
        run.log_artifact(out_dir / CURVES_FILE, "plots")
    return summary
