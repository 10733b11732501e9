"""Recovery demos: the cloned policy drives an episode to a random step, then the retargeting operator that
synthesised LH_demo takes over from wherever the policy left the scene and finishes the plan (DAgger's
aggregation, with the expert's continuation as the label: roll in with the learner, roll out with the expert).

Why: 16 LH demos with one timeline cover a narrow band of states, and the cloned policy's own small errors
(faster lifts, a different wait pose, a fruit held further out) take it out of the band, where it has never
seen what to do (README, "Where the cloned policy leaves the demos"). A recovery demo's frames from the handover
on are labelled as LH_demo's are (`relabel_goals`) and show the way back from the states the policy reaches.
Only continuations that finish every plan step are kept, as LH_demo keeps only successful demos.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from maptca.planner.demo import DPASource, RetargetingOperator
from maptca.policy.action import pose_action
from maptca.policy.features import WindowBuffer
from maptca.policy.runtime import PolicyEnv, PolicyEnvSpec
from maptca.policy.tca import TCAPolicy
from maptca.sim.robot import ARMS
from maptca.sim.task_space import CMD_PER_ARM
from maptca.train.checkpoint import torch_threads
from maptca.train.demos import DemoEpisode, relabel_goals

log = logging.getLogger(__name__)

EXPERT_MAX_STEPS = 2500   # the operator's own limit when it synthesises a whole LH demo


@dataclass(frozen=True)
class RecoveryConfig:
    """How many recovery demos are tried and where the handover falls.

    Attributes:
        episodes: roll-ins tried (one scene seed each, from `seed0`); those whose continuation fails are dropped.
        seed0: first scene seed (kept apart from LH_demo's and the evaluation's seeds).
        max_handover: the handover is at the k-th step start of the policy's episode (`recovery_episode`), k drawn
            uniformly from 1..max_handover.
    """

    episodes: int = 32
    seed0: int = 10_000
    max_handover: int = 4

    def __post_init__(self):
        if self.episodes < 0:
            raise ValueError(f"RecoveryConfig.episodes must be >= 0; got {self.episodes}")
        if self.max_handover < 1:
            raise ValueError(f"RecoveryConfig.max_handover must be >= 1; got {self.max_handover}")


@dataclass
class RecoveryStats:
    tried: int = 0
    kept: int = 0
    finished_before_handover: int = 0
    expert_failed: int = 0
    labelled_frames: int = 0


def _observe(penv: PolicyEnv) -> tuple[np.ndarray, np.ndarray, float]:
    """The policy's view of the live scene (VA frame, plan progress (S, 3), R_LLM(o_t)), as `PolicyEnv` gives it,
    without switching hand presets (the operator selects its own)."""
    e = penv.env
    progress = penv.reward.progress(e.data, e.pa_done)
    r_now = float(penv.reward.evaluate(e.data, e.pa_done)[0])
    o = e._obs()
    return penv.va.frame(o["state"], o["environment_state"], e.steps, penv.clock.update(progress)), progress, r_now


def _layer_pose(layer) -> np.ndarray:
    return np.stack([np.concatenate([layer.pos[arm], layer.quat[arm]]) for arm in ARMS])


def _step_starts(env, before: dict) -> bool:
    """Whether a handover may happen now: an arm's plan step has just become active while the other arm has none
    (it waits or is finished). The operator then starts that step where the phase clock starts it too; an arm
    in the middle of a step would restart its skill from the beginning at a clock that says "half done", a
    label the demos contradict."""
    now = {arm: (s.key if (s := env.active_step(arm)) is not None else None) for arm in ARMS}
    started = [arm for arm in ARMS if now[arm] is not None and now[arm] != before[arm]]
    before.update(now)
    return len(started) == 1 and all(now[arm] is None for arm in ARMS if arm not in started)


@torch.inference_mode()
def recovery_episode(policy: TCAPolicy, spec: PolicyEnvSpec, source: DPASource, seed: int, handover: int,
                     stats: RecoveryStats | None = None) -> DemoEpisode | None:
    """One recovery demo: the policy's mean action from the scene of `seed` until the `handover`-th moment at
    which one arm starts a plan step while the other has none (`_step_starts`; 0: at the reset), then the
    retargeting operator on the plan steps not yet done. None if the plan finished or the horizon came first, or
    the operator did not finish the plan."""
    stats = stats if stats is not None else RecoveryStats()
    stats.tried += 1
    penv = PolicyEnv(spec)
    try:
        env = penv.env
        env.config = dataclasses.replace(env.config, max_steps=spec.horizon + EXPERT_MAX_STEPS + 1)
        obs, _ = penv.reset(seed=seed)
        S = len(env.plan)
        va, progress, r_now = [obs["va"]], [obs["progress"][:S]], [float(obs["r_now"][0])]
        win = WindowBuffer(obs["va"][None], policy.config.window)
        device = next(policy.parameters()).device
        active = {arm: (s.key if (s := env.active_step(arm)) is not None else None) for arm in ARMS}
        starts = 0
        while starts < handover:
            if env.steps >= spec.horizon:
                stats.finished_before_handover += 1
                return None
            mean, _ = policy(torch.tensor(win.buf, device=device), torch.tensor(obs["progress"][None], device=device),
                             torch.tensor(obs["r_now"], device=device))
            obs, _, terminated, _, _ = penv.step(policy.env_action(mean)[0].cpu().numpy().astype(np.float64))
            if terminated:
                stats.finished_before_handover += 1
                return None
            win.push(obs["va"][None], np.zeros(1, bool))
            va.append(obs["va"])
            progress.append(obs["progress"][:S])
            r_now.append(float(obs["r_now"][0]))
            starts += _step_starts(env, active)
        handover = env.steps
        op = RetargetingOperator(env, source, np.random.default_rng(seed))
        for arm in ARMS:   # the operator's idle arm holds what the policy's hand holds
            op.trigger[arm] = env.layer.closure[arm]
        poses = []

        def record() -> dict:
            if poses:   # the state the operator acts in next; the first one is the policy's last
                f, p, r = _observe(penv)
                va.append(f)
                progress.append(p)
                r_now.append(r)
            poses.append(_layer_pose(env.layer))
            return {}
        op.frame_extras = record
        remaining = tuple(s for s in env.plan if not env.pa_done[s.key])
        ep = op.run_steps(remaining, max_steps=EXPERT_MAX_STEPS)
        if not ep.frames or not all(env.pa_done.values()):
            stats.expert_failed += 1
            return None
        poses = poses[1:] + [_layer_pose(env.layer)]   # the target after step t is the one before step t + 1
    finally:
        penv.close()
    command = np.stack([f["command"] for f in ep.frames])
    expert = pose_action(np.stack(poses), command[:, [6, CMD_PER_ARM + 6]])
    prog = np.stack(progress)
    action = np.zeros((len(va), expert.shape[1]), np.float32)
    action[handover:] = relabel_goals(expert, prog[handover:], env.plan)
    stats.kept += 1
    stats.labelled_frames += len(expert)
    return DemoEpisode(va=np.stack(va), progress=prog, r_now=np.array(r_now, np.float32), action=action,
                       noise_mask=penv.va.physical_mask(), labelled_from=handover)


def collect_recovery(policy: TCAPolicy, spec: PolicyEnvSpec, source: DPASource, config: RecoveryConfig,
                     progress: bool = True) -> tuple[list[DemoEpisode], RecoveryStats]:
    """`config.episodes` recovery demos tried on seeds from `config.seed0`; the successful ones and the counts."""
    policy.eval()
    rng = np.random.default_rng(config.seed0)
    stats, out = RecoveryStats(), []
    with torch_threads(1):
        for k in tqdm(range(config.episodes), desc="recovery demos", leave=False, disable=not progress):
            handover = int(rng.integers(1, config.max_handover + 1))
            ep = recovery_episode(policy, spec, source, config.seed0 + k, handover, stats)
            if ep is not None:
                out.append(ep)
    log.info("recovery demos: %d of %d kept (%d finished before the handover, %d not finished by the operator), "
             "%d labelled frames", stats.kept, stats.tried, stats.finished_before_handover, stats.expert_failed,
             stats.labelled_frames)
    return out, stats
