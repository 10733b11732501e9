"""The training assets: ``bc_checkpoint`` (behavior cloning on LH_demo) and ``dappo_checkpoint`` (DA-PPO on
R_LLM from the BC weights), one per scene variant, each one MLflow run."""

# No `from __future__ import annotations` here: Dagster checks the `context` annotation at definition time.
import base64
import json
from pathlib import Path
from typing import Literal, Optional

from dagster import (AssetCheckExecutionContext, AssetCheckResult, AssetCheckSeverity, AssetExecutionContext, Config,
                     MaterializeResult, MetadataValue, asset, asset_check)
from pydantic import Field, field_validator

from assets_defs.code_version import code_version_of
from assets_defs.lh_demo import lh_demo
from assets_defs.lineage import check_partitions
from assets_defs.partitions import variant_partitions
from assets_defs.planner import _load_reply, lh_plan, r_llm
from assets_defs.resources import Storage
from maptca.sim.tasks import variant

# what each training asset calls; its version counts every module these import too (`code_version_of`), and
# no more: a change to DA-PPO leaves BC's version, and so its trainings, as they are
BC_MODULES = ("maptca.train.bc_stage", "maptca.rag.embedder")
DAPPO_MODULES = ("maptca.train.dappo_stage",)
BC_CODE_VERSION = code_version_of(*BC_MODULES)
DAPPO_CODE_VERSION = code_version_of(*DAPPO_MODULES)


def _device(v: str) -> str:
    import torch

    try:
        dev = torch.device(v)
    except RuntimeError:
        raise ValueError(f"device must be a torch device such as 'cpu' or 'cuda:0'; got {v!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {v!r} asked for, but this machine has no CUDA device")
    return v


# The first seed of eval_report's episodes, which the checkpoints' own checks share: nothing is selected on a
# check, and MAP-TCA's DA-PPO check is then the very evaluation eval_report reports (kept in the eval cache).
EVAL_SEED = 20_000
VAL_SEED = 30_000    # the validation scenes of DAgger's rounds and of DA-PPO against BC (apart from the evaluation's)


class _TrainingConfig(Config):
    """What both training assets share: the evaluation of the checkpoint, the seed and where torch runs."""

    eval_episodes: int = Field(default=8, ge=1, description="evaluation episodes of the checkpoint")
    eval_seed: int = Field(default=EVAL_SEED, description="first seed of the evaluation episodes")
    eval_envs: int = Field(default=8, ge=1, description="parallel envs of the evaluation")
    seed: int = 0
    device: str = "cpu"
    threads: int = Field(default=1, ge=1, description="torch threads of the learning steps")

    @field_validator("device")
    @classmethod
    def _check_device(cls, v: str) -> str:
        return _device(v)


class BCCheckpointConfig(_TrainingConfig):
    """Behavior cloning on LH_demo, the TCA sizes, and the quick evaluation of the checkpoint."""

    epochs: int = Field(default=30, ge=1)
    batch_size: int = Field(default=256, ge=1)
    lr: float = Field(default=3e-4, gt=0)
    obs_noise: float = Field(default=0.3, ge=0, description="VA input noise, in feature stds")
    ema_decay: float = Field(default=0.99, ge=0, lt=1, description="the checkpoint is the exponential moving average "
                             "of the weights over the steps with this decay (about the last 1/(1-decay) steps; 0: "
                             "the last step's weights)")
    val_fraction: float = Field(default=0.2, ge=0, lt=1, description="held-out share of the LH demos")
    horizon_factor: float = Field(default=1.5, ge=1, description="episode horizon = this x the longest LH demo")
    window: int = Field(default=4, ge=1, description="VA frames the LH context encoder sees")
    d_model: int = Field(default=64, ge=8)
    n_heads: int = Field(default=4, ge=1)
    lh_layers: int = Field(default=1, ge=1, description="self-attention layers of the LH context encoder")
    push_hands: bool = Field(default=False, description="the VA frame holds the hand of each arm that pushes while "
                             "it pushes (a push is a path the objects do not show; elsewhere the hand teaches "
                             "\"target = here\")")
    release_hands: list[str] = Field(
        default=[], description="the containers on whose releases the VA frame holds the releasing arm's hand "
        "closure (the demos open the hand part-way there, rise and then open fully: phases the objects do not "
        "show). It helped lh4's tray; on lh2's drawer it collapsed a chain")
    hide_pushed: bool = Field(default=False, description="the VA frame hides the poses of what a free push moves "
                              "(the drawer and the items in it, the tray and its fruit) while it pushes, and the "
                              "demos' push frames are labelled with one demo's path: the push follows a path in "
                              "time instead of chasing the drawer it moves")
    dagger_rounds: int = Field(default=0, ge=0, description="rounds of keypose-oracle corrections after BC "
                               "(DAgger: the policy drives new scenes, lifts, moves, tilts and releases are "
                               "labelled with the demos' rest pose for the step, pushes with their mean trajectory; "
                               "0: plain BC)")
    dagger_episodes: int = Field(default=48, ge=1, description="scenes the policy drives per DAgger round")
    dagger_envs: int = Field(default=24, ge=1, description="parallel envs of the DAgger rollouts")
    dagger_stride: int = Field(default=2, ge=1, description="every n-th labelled frame is kept")
    dagger_demo_repeat: int = Field(default=2, ge=1, description="times each demo sample counts in the retraining "
                                    "set (holds and pulls are never labelled: the demos keep their share)")
    dagger_stall_factors: list[Optional[float]] = Field(
        default=[1.5], description="stall caps, one chain of DAgger rounds each: an arm is labelled until it has been "
        "on its step this many times the demos' longest run of it (a stalled step floods the corrections with "
        "near-copies; null: no cap). The validation picks among BC and every chain's rounds")
    dagger_oracles: list[str] = Field(
        default=["plain"], description="the DAgger oracles, one chain per stall cap each: \"plain\"; \"grasps\" "
        "labels the grasps too, with the demos' mean grasp trajectory relative to the object (it helped lh1 and lh4 "
        "and hurt lh2 and lh3); \"place\" labels a move's and a release's position by where the demos put the "
        "object beside what its target already holds; \"grasps+place\" both. Several let the validation choose")
    dagger_val_episodes: int = Field(default=25, ge=0, description="validation scenes (seeds from 30000) that BC's "
                                     "and every chain's rounds' policies run; the best is the checkpoint (0: the "
                                     "last chain's last round)")
    dagger_val_top: int = Field(default=0, ge=0, description="the best candidates on the validation scenes that "
                                "run dagger_val_more_episodes more (the next seeds); the best on all of them is the "
                                "checkpoint (0: the best on dagger_val_episodes)")
    dagger_val_more_episodes: int = Field(default=75, ge=0, description="the further validation scenes of the "
                                          "dagger_val_top best candidates")
    dagger_val_ensembles: list[int] = Field(default=[], description="member counts k (2 to dagger_val_top): the "
                                            "ensemble of the k best re-validated candidates (their commands "
                                            "combined: dagger_val_ensemble_combine) runs the same scenes, and "
                                            "is the checkpoint if it scores above the best single candidate")
    dagger_val_ensemble_combine: Literal["mean", "medoid"] = Field(
        default="mean", description="how an ensemble combines its members' commands: their mean, or per arm the "
        "command of the member nearest the others (\"medoid\")")
    dagger_demo_releases: list[str] = Field(
        default=[], description="the containers whose releases the DAgger oracles leave to the demos (the demos "
        "let go there gently: open part-way, rise, open fully; the oracle opens in place): their frames come from "
        "the demos alone. Into lh4's tray the oracle's release blocked the policy's; into lh2's drawer it is what "
        "the releases need")
    dagger_val_push_expert: bool = Field(default=False, description="on a plan with a free push (a drawer, a "
                                         "tray), a BC policy that sees its pushing hand (push_hands) drives each "
                                         "free push of the best re-validated candidate; scored on the same scenes, "
                                         "that is the checkpoint if it scores higher (needs dagger_val_top)")
    extra_seeds: list[int] = Field(default=[], description="further seeds at which the candidate the validation "
                                   "keeps is trained again from scratch (its held-out split, weights, batches and "
                                   "DAgger scenes' corrections); the validation then keeps the best of all "
                                   "(needs dagger_val_episodes > 0)")

    @field_validator("release_hands", "dagger_demo_releases")
    @classmethod
    def _check_containers(cls, v: list[str], info) -> list[str]:
        from maptca.policy.features import release_containers

        return list(release_containers(f"bc_checkpoint.{info.field_name}", v))


class DAPPOCheckpointConfig(_TrainingConfig):
    """DA-PPO fine-tuning from the BC weights, and the quick evaluation of the checkpoint."""

    iterations: int = Field(default=5, ge=1)
    num_envs: int = Field(default=8, ge=1, description="parallel envs (the paper: 500 on a GPU)")
    num_workers: int = Field(default=2, ge=0, description="env processes, this one included")
    rollout_steps: int = Field(default=0, ge=0, description="steps per env per iteration; 0: the episode horizon")
    lr: float = Field(default=1e-5, gt=0)
    update_epochs: int = Field(default=2, ge=1)
    minibatch_size: int = Field(default=512, ge=1)
    demo_lambda: float = Field(default=1.0, ge=0, description="lambda of eq. (5)")
    demo_decay: float = Field(default=0.9, ge=0, le=1)
    reward_scale: float = Field(default=0.1, gt=0)
    critic_warmup: int = Field(default=1, ge=0, description="first iterations that train only the critic head")
    target_kl: float = Field(default=0.02, ge=0, description="update epochs stop past this approximate KL (0: off)")
    explore_std_scale: float = Field(default=0.3, gt=0, description="BC's action std is multiplied by this at the "
                                     "start of DA-PPO (the rollouts' exploration)")
    val_episodes: int = Field(default=0, ge=0, description="validation scenes (seeds from val_seed) that BC's and "
                              "the fine-tuned policy run; the better is the checkpoint, BC's on a tie (0: the "
                              "fine-tuned one, unchecked)")
    val_margin: float = Field(default=1.0, ge=0, description="the fine-tuned policy is the checkpoint only where "
                              "it validates better than BC's by more than this many standard errors of the "
                              "per-scene difference (0: by anything; BC's on a tie)")
    val_seed: int = Field(default=VAL_SEED, description="first seed of the validation scenes (DAgger's: BC's "
                          "scores come from the evaluation cache)")


def _cached_eval(storage: Storage, episodes: int, seed: int, envs: int):
    """A closed-loop evaluation on seeds from `seed`, its results kept in the storage's eval cache."""
    from maptca.train.stages import CheckpointEval

    return CheckpointEval(episodes, seed, envs, cache_dir=storage.path("eval_cache"))


def checkpoint_eval(config: _TrainingConfig, storage: Storage):
    """The closed-loop check a training config asks for."""
    return _cached_eval(storage, config.eval_episodes, config.eval_seed, config.eval_envs)


def dappo_validation(config: DAPPOCheckpointConfig, storage: Storage):
    """The validation that decides between BC's and DA-PPO's policy (None: none), on the check's envs."""
    return _cached_eval(storage, config.val_episodes, config.val_seed, config.eval_envs) if config.val_episodes else None


def bc_settings(config: BCCheckpointConfig, **sizes):
    """The library's BCConfig and the TCA sizes (plus `sizes`, e.g. use_context=False) of a BC config section."""
    from maptca.train.bc import BCConfig

    bc = BCConfig(epochs=config.epochs, batch_size=config.batch_size, lr=config.lr, obs_noise=config.obs_noise,
                  ema_decay=config.ema_decay, seed=config.seed, device=config.device, threads=config.threads)
    return bc, {"window": config.window, "d_model": config.d_model, "n_heads": config.n_heads,
                "lh_layers": config.lh_layers, "push_hands": config.push_hands, "release_hands": config.release_hands,
                "hide_pushed": config.hide_pushed, **sizes}


def dagger_settings(config: BCCheckpointConfig):
    """The library's DAggerConfig of a BC config section."""
    from maptca.train.dagger import DAggerConfig

    return DAggerConfig(rounds=config.dagger_rounds, episodes=config.dagger_episodes, num_envs=config.dagger_envs,
                        stride=config.dagger_stride, demo_repeat=config.dagger_demo_repeat,
                        stall_factors=config.dagger_stall_factors, oracles=config.dagger_oracles,
                        val_episodes=config.dagger_val_episodes, val_seed0=VAL_SEED,
                        val_top=config.dagger_val_top, val_more_episodes=config.dagger_val_more_episodes,
                        val_ensemble_sizes=config.dagger_val_ensembles,
                        val_ensemble_combine=config.dagger_val_ensemble_combine,
                        val_push_expert=config.dagger_val_push_expert,
                        demo_releases=config.dagger_demo_releases)


def dagger_trainings(config: BCCheckpointConfig) -> int:
    """The trainings of a BC stage at most: BC's, then one per DAgger round of each chain (a stall cap and an
    oracle), then BC's and one chain's rounds again at each extra seed (the kept chain, or the best one where BC
    is kept), and the push expert's."""
    return (1 + config.dagger_rounds * len(dagger_settings(config).chains)
            + (1 + config.dagger_rounds) * len(config.extra_seeds) + int(config.dagger_val_push_expert))


def ppo_settings(config: DAPPOCheckpointConfig):
    """The library's DAPPOConfig of a DA-PPO config section."""
    from maptca.train.dappo import DAPPOConfig

    return DAPPOConfig(iterations=config.iterations, num_envs=config.num_envs, num_workers=config.num_workers,
                       rollout_steps=config.rollout_steps, lr=config.lr, update_epochs=config.update_epochs,
                       minibatch_size=config.minibatch_size, demo_lambda=config.demo_lambda,
                       demo_decay=config.demo_decay, reward_scale=config.reward_scale,
                       critic_warmup=config.critic_warmup, target_kl=config.target_kl,
                       explore_std_scale=config.explore_std_scale, seed=config.seed,
                       device=config.device, threads=config.threads)


def _task_data(storage: Storage, partition: str, *, horizon_factor: float | None = None,
               horizon: int | None = None):
    """The partition's plan and LH_demo; the horizon given, or `horizon_factor` x the longest demo (exactly one:
    a default factor would silently give a horizon other than the config's)."""
    from maptca.train.stages import TaskData, demo_horizon

    if (horizon_factor is None) == (horizon is None):
        raise ValueError(f"_task_data needs horizon_factor or horizon, not both or neither; got horizon_factor "
                         f"{horizon_factor!r}, horizon {horizon!r}")
    task, objects = variant(partition)
    root = storage.dataset_path(f"maptca/lh_demo_{partition}")
    return TaskData(partition, task, tuple(objects), _load_reply(str(storage.path("planner", partition))), root,
                    demo_horizon(root, horizon_factor) if horizon is None else horizon)


def training_tags(context: AssetExecutionContext, method: str, code_version: str) -> dict[str, str]:
    return {"dagster_run_id": context.run.run_id, "asset": context.asset_key.to_user_string(),
            "partition": context.partition_key, "method": method, "code_version": code_version}


def training_metadata(summary: dict, out: Path) -> dict:
    ev = summary["eval"]
    rows = ["| plan step | success |", "|---|---|"] + [f"| {k} | {v:.2f} |" for k, v in ev["pa_success"].items()]
    png = (out / "curves.png").read_bytes()
    return {
        "path": MetadataValue.path(str(out)),
        "mlflow_run_id": summary["mlflow_run_id"],
        "final_losses": MetadataValue.json({k: round(v, 5) for k, v in summary["final"].items() if k.startswith("losses/")}),
        "eval_average_pa_success": round(ev["average_pa_success"], 3),
        "eval_task_success": round(ev["task_success"], 3),
        "eval_episodes": ev["episodes"],
        "eval_sim_unstable_episodes": ev["sim_unstable_episodes"],
        "pa_success": MetadataValue.md("\n".join(rows)),
        **(_dagger_metadata(summary) if summary.get("dagger_val_pa_success") else {}),
        **({"val_pa_success": MetadataValue.json({k: round(v, 3) for k, v in summary["val_pa_success"].items()}),
            "val_gain": MetadataValue.json({k: round(v, 4) for k, v in summary["val_gain"].items()}),
            "kept": summary["kept"], "finetuned_policy": MetadataValue.path(str(out / summary["finetuned_policy"]))}
           if summary.get("val_pa_success") else {}),
        "training_curves": MetadataValue.md(f"![curves](data:image/png;base64,{base64.b64encode(png).decode()})"),
    }


def _dagger_metadata(summary: dict) -> dict:
    """Per candidate of the DAgger validation (BC, each chain's rounds): its score and corrections; the best
    ones' scores on the further validation scenes too, their ensembles' and the push expert's; the candidate the
    extra seeds trained again; the kept one."""
    names = summary["dagger_candidates"]
    return {"dagger_val_pa_success": MetadataValue.json(dict(zip(names, (round(v, 3) for v in
                                                                      summary["dagger_val_pa_success"])))),
            "dagger_corrections": MetadataValue.json(dict(zip(names, summary["dagger_corrections"]))),
            **({"dagger_revalidated": MetadataValue.json({k: round(v, 3) for k, v in again.items()})}
               if (again := summary.get("dagger_revalidated")) else {}),
            **({"dagger_ensembles": MetadataValue.json({k: round(v, 3) for k, v in ens.items()})}
               if (ens := summary.get("dagger_ensembles")) else {}),
            **({"dagger_push_expert": MetadataValue.json({push["name"]: round(push["val_pa_success"], 3)})}
               if (push := summary.get("dagger_push_expert")) else {}),
            **({"dagger_reseeded": MetadataValue.text(reseeded)}
               if (reseeded := summary.get("dagger_reseeded")) else {}),
            "dagger_kept": summary["dagger_kept"]}


@asset(partitions_def=variant_partitions, code_version=BC_CODE_VERSION, group_name="policy",
       kinds={"pytorch", "mlflow"}, deps=[lh_demo, lh_plan, r_llm])
def bc_checkpoint(context: AssetExecutionContext, config: BCCheckpointConfig, storage: Storage) -> MaterializeResult:
    """The TCA policy after behavior cloning on LH_demo (offline phase), with its held-out loss and PA success."""
    from maptca.rag.embedder import Embedder
    from maptca.train.bc_stage import run_bc_stage

    partition = context.partition_key
    data = _task_data(storage, partition, horizon_factor=config.horizon_factor)
    bc, sizes = bc_settings(config)
    out = storage.path("bc_checkpoint", partition)
    epochs = config.epochs * dagger_trainings(config)
    summary = run_bc_stage(data, sizes, bc, config.val_fraction, out, storage.path("work", "bc_checkpoint", partition),
                           storage.tracker(partition), training_tags(context, "MAP-TCA/bc", BC_CODE_VERSION),
                           checkpoint_eval(config, storage), Embedder(),
                           on_epoch_end=lambda e: context.log.info(f"BC epoch {e}/{epochs}"),
                           dagger=dagger_settings(config), extra_seeds=config.extra_seeds,
                           code_version=BC_CODE_VERSION)
    context.log.info(f"BC {partition}: val loss {summary['final']['losses/bc_val_loss']:.4f}, "
                     f"PA success {summary['eval']['average_pa_success']:.2f}")
    return MaterializeResult(metadata=training_metadata(summary, out))


@asset(partitions_def=variant_partitions, code_version=DAPPO_CODE_VERSION, group_name="policy",
       kinds={"pytorch", "mlflow"}, deps=[bc_checkpoint, r_llm])
def dappo_checkpoint(context: AssetExecutionContext, config: DAPPOCheckpointConfig,
                     storage: Storage) -> MaterializeResult:
    """The TCA policy fine-tuned online with DA-PPO on R_LLM in parallel envs, from the BC weights."""
    from maptca.train.dappo_stage import run_dappo_stage
    from maptca.train.stages import METRICS_FILE

    partition = context.partition_key
    bc_dir = storage.path("bc_checkpoint", partition)
    # the time scale the BC policy learned (run_dappo_stage checks it against the policy file)
    horizon = int(json.loads((bc_dir / METRICS_FILE).read_text())["horizon"])
    data = _task_data(storage, partition, horizon=horizon)
    ppo = ppo_settings(config)
    out = storage.path("dappo_checkpoint", partition)
    summary = run_dappo_stage(data, bc_dir, ppo, out, storage.path("work", "dappo_checkpoint", partition),
                              storage.tracker(partition), training_tags(context, "MAP-TCA", DAPPO_CODE_VERSION),
                              checkpoint_eval(config, storage),
                              on_iteration_end=lambda i: context.log.info(f"DA-PPO iteration {i}/{config.iterations}"),
                              validation=dappo_validation(config, storage), val_margin=config.val_margin,
                              code_version=DAPPO_CODE_VERSION)
    context.log.info(f"DA-PPO {partition}: PA success {summary['eval']['average_pa_success']:.2f}")
    return MaterializeResult(metadata=training_metadata(summary, out))


def policy_file_check(assets_def, policy_file, name: str):
    """A blocking asset check: every materialized partition's policy file loads as a TCA policy (a corrupted,
    truncated or foreign file fails it, naming the file, and stops what would read it in the same run)."""

    @asset_check(asset=assets_def, name=name, blocking=True,
                 description="the policy checkpoint of every materialized partition loads (format, weights, config)")
    def _check(context: AssetCheckExecutionContext, storage: Storage) -> AssetCheckResult:
        from maptca.train.checkpoint import CheckpointError, load_policy

        problems, checked = [], 0
        for partition in check_partitions(context, assets_def.key):
            path = policy_file(storage, partition)
            checked += 1
            try:
                load_policy(path)
            except (CheckpointError, FileNotFoundError, OSError) as e:
                problems.append(f"{partition}: {e}")
        return AssetCheckResult(passed=not problems, severity=AssetCheckSeverity.ERROR,
                                metadata={"problems": MetadataValue.md("\n".join(f"- {p}" for p in problems) or "none"),
                                          "checked": checked})

    return _check


bc_checkpoint_loads = policy_file_check(bc_checkpoint, lambda s, p: s.path("bc_checkpoint", p, "policy.pt"),
                                        "bc_checkpoint_loads")
dappo_checkpoint_loads = policy_file_check(dappo_checkpoint, lambda s, p: s.path("dappo_checkpoint", p, "policy.pt"),
                                           "dappo_checkpoint_loads")
