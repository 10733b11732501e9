"""The baselines of Table II: ``lh_teleop_dataset`` (whole-task teleop demos of LH#1-4, seen objects) and the
two policies trained on it with the task's hand-written reward: ``tca_checkpoint`` (the TCA architecture) and
``damat_checkpoint`` (DA-MAT: the same transformer on observations only, no language or plan context). Both
run BC then DA-PPO with the budget of MAP-TCA's ``bc_checkpoint`` + ``dappo_checkpoint`` (the presets copy
those sections)."""

# No `from __future__ import annotations` here: Dagster checks the `context` annotation at definition time.
from dagster import AssetExecutionContext, Config, MaterializeResult, MetadataValue, asset
from pydantic import Field

from assets_defs.code_version import code_version_of
from assets_defs.lh_demo import LHDemoConfig, collect_demos_until, lh_dataset_check
from assets_defs.partitions import task_partitions
from assets_defs.resources import Storage
from assets_defs.training import (BC_MODULES, DAPPO_MODULES, BCCheckpointConfig, DAPPOCheckpointConfig,
                                  bc_settings, checkpoint_eval, dagger_settings, dagger_trainings, dappo_validation,
                                  policy_file_check, ppo_settings, training_metadata, training_tags)
from maptca.sim.tasks import TASKS

TELEOP_CODE_VERSION = code_version_of("maptca.baselines.teleop", "maptca.baselines.handwritten", "maptca.planner.demo",
                                      "maptca.planner.lh_demo_io", "maptca.planner.reward", "maptca.teleop.scripted",
                                      "maptca.sim.env", "maptca.sim.nominal")
BASELINE_CODE_VERSION = code_version_of("maptca.baselines.handwritten", *sorted(set(BC_MODULES + DAPPO_MODULES)))


def teleop_root(storage: Storage, task: str):
    return storage.dataset_path(f"maptca/lh_teleop_{task}")


def final_policy(storage: Storage, asset_name: str, task: str):
    """A baseline's finished policy file (after DA-PPO): what its check loads and the evaluation runs."""
    return storage.path(asset_name, task, "dappo", "policy.pt")


@asset(partitions_def=task_partitions, code_version=TELEOP_CODE_VERSION, group_name="baselines", kinds={"lerobot"})
def lh_teleop_dataset(context: AssetExecutionContext, config: LHDemoConfig, storage: Storage) -> MaterializeResult:
    """LH human demonstrations: whole LH tasks performed through the teleoperation module on the seen objects,
    scored by the task's hand-written reward; LeRobot format, the same features as LH_demo."""
    from maptca.baselines.handwritten import hand_written_reply
    from maptca.baselines.teleop import record_teleop_demo
    from maptca.planner.lh_demo_io import write_lh_demos
    from maptca.sim.nominal import scene_bodies

    task = context.partition_key
    demos = collect_demos_until(lambda seed: record_teleop_demo(task, seed), config, context.log)
    wins = sum(d.success for d in demos)
    root = teleop_root(storage, task)
    bodies = scene_bodies(task, TASKS[task].default_objects)
    write_lh_demos(demos, root, f"maptca/lh_teleop_{task}", fps=25, request=TASKS[task].request, bodies=bodies,
                   meta={"task": task, "objects": list(TASKS[task].default_objects), "success_rate": wins / len(demos),
                         "tries": len(demos), "reward": "hand-written", "plan": "reference",
                         "reply": hand_written_reply(task).model_dump()})
    kept = [d for d in demos if d.success]
    return MaterializeResult(metadata={
        "path": MetadataValue.path(str(root)), "demos": len(kept), "tries": len(demos),
        "recording_success": round(wins / len(demos), 3), "frames": int(sum(len(d.reward) for d in kept)),
        "mean_length": round(float(sum(len(d.reward) for d in kept) / len(kept)), 1),
    })


class BaselineCheckpointConfig(Config):
    """BC then DA-PPO on the LH teleop demos; the sections have the fields of the MAP-TCA training assets."""

    bc: BCCheckpointConfig = Field(default_factory=BCCheckpointConfig)
    dappo: DAPPOCheckpointConfig = Field(default_factory=DAPPOCheckpointConfig)


def _train_baseline(context: AssetExecutionContext, config: BaselineCheckpointConfig, storage: Storage,
                    asset_name: str, method: str, use_context: bool) -> MaterializeResult:
    from maptca.baselines.handwritten import hand_written_reply
    from maptca.rag.embedder import Embedder
    from maptca.train.bc_stage import run_bc_stage
    from maptca.train.dappo_stage import run_dappo_stage
    from maptca.train.stages import TaskData, demo_horizon

    task = context.partition_key
    root = teleop_root(storage, task)
    data = TaskData(task, task, tuple(TASKS[task].default_objects), hand_written_reply(task), root,
                    demo_horizon(root, config.bc.horizon_factor))
    bc, sizes = bc_settings(config.bc, use_context=use_context)
    bc_out, out = storage.path(asset_name, task, "bc"), final_policy(storage, asset_name, task).parent
    tracker = storage.tracker(task)
    epochs = config.bc.epochs * dagger_trainings(config.bc)
    bc_summary = run_bc_stage(data, sizes, bc, config.bc.val_fraction, bc_out, storage.path("work", asset_name, task, "bc"),
                              tracker, training_tags(context, f"{method}/bc", BASELINE_CODE_VERSION),
                              checkpoint_eval(config.bc, storage), Embedder(),
                              on_epoch_end=lambda e: context.log.info(f"{method} BC epoch {e}/{epochs}"),
                              run_name=f"{asset_name}/bc", dagger=dagger_settings(config.bc),
                              extra_seeds=config.bc.extra_seeds, code_version=BASELINE_CODE_VERSION)
    summary = run_dappo_stage(data, bc_out, ppo_settings(config.dappo), out,
                              storage.path("work", asset_name, task, "dappo"), tracker,
                              training_tags(context, method, BASELINE_CODE_VERSION),
                              checkpoint_eval(config.dappo, storage), run_name=asset_name,
                              validation=dappo_validation(config.dappo, storage), val_margin=config.dappo.val_margin,
                              code_version=BASELINE_CODE_VERSION,
                              on_iteration_end=lambda i: context.log.info(
                                  f"{method} DA-PPO iteration {i}/{config.dappo.iterations}"))
    context.log.info(f"{method} {task}: BC PA success {bc_summary['eval']['average_pa_success']:.2f}, "
                     f"DA-PPO {summary['eval']['average_pa_success']:.2f}")
    return MaterializeResult(metadata={**training_metadata(summary, out),
                                       "bc_eval_average_pa_success": round(bc_summary["eval"]["average_pa_success"], 3),
                                       "use_context": use_context})


@asset(partitions_def=task_partitions, code_version=BASELINE_CODE_VERSION, group_name="baselines",
       kinds={"pytorch", "mlflow"}, deps=[lh_teleop_dataset])
def tca_checkpoint(context: AssetExecutionContext, config: BaselineCheckpointConfig,
                   storage: Storage) -> MaterializeResult:
    """The TCA baseline: the TCA architecture (plan and demo context) on the LH teleop demos and the task's
    reference plan, BC then DA-PPO on the hand-written reward."""
    return _train_baseline(context, config, storage, "tca_checkpoint", "TCA", use_context=True)


@asset(partitions_def=task_partitions, code_version=BASELINE_CODE_VERSION, group_name="baselines",
       kinds={"pytorch", "mlflow"}, deps=[lh_teleop_dataset])
def damat_checkpoint(context: AssetExecutionContext, config: BaselineCheckpointConfig,
                     storage: Storage) -> MaterializeResult:
    """The DA-MAT baseline: the same transformer without language or plan context (observations only), BC then
    DA-PPO with the demonstration-gradient loss (eq. 5) on the hand-written reward."""
    return _train_baseline(context, config, storage, "damat_checkpoint", "DA-MAT", use_context=False)


tca_checkpoint_loads = policy_file_check(tca_checkpoint, lambda s, t: final_policy(s, "tca_checkpoint", t),
                                         "tca_checkpoint_loads")
damat_checkpoint_loads = policy_file_check(damat_checkpoint, lambda s, t: final_policy(s, "damat_checkpoint", t),
                                           "damat_checkpoint_loads")
lh_teleop_dataset_sound = lh_dataset_check(lh_teleop_dataset, teleop_root, "lh_teleop_dataset_sound",
                                           "teleop demo")
