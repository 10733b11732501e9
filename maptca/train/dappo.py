"""Demo-Augmented PPO (the online phase): clipped PPO on R_LLM with GAE, the encoder's value loss (eq. 4) and
the decoder's demonstration loss weighted by lambda (eq. 5), collecting experience from the parallel
`VectorEnv` on both cores.

Reads top to bottom like CleanRL's ppo_continuous_action: config, rollout, advantages, update, logging.
Unlike CleanRL it is a function (config, env spec, policy, demos, metrics sink) and every iteration starts
from a seeded reset of all envs, so that a checkpoint at an iteration boundary resumes to exactly the run
that was not interrupted. One iteration collects `rollout_steps` (default: the episode horizon, i.e. a whole
LH episode per env) from each of `num_envs` envs.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from maptca.policy.features import WindowBuffer
from maptca.policy.runtime import PolicyEnvSpec
from maptca.policy.tca import TCAPolicy
from maptca.sim.vector import VectorEnv
from maptca.train.checkpoint import (restore_training, resume_state, rng_state, save_atomic, torch_threads,
                                     training_state)
from maptca.train.demos import Samples
from maptca.train.losses import clipped_policy_loss, demo_loss, encoder_value_loss, gae

log = logging.getLogger(__name__)


@dataclass
class DAPPOConfig:
    """DA-PPO hyperparameters (names as in CleanRL where they exist)."""

    iterations: int = 6
    num_envs: int = 8
    num_workers: int = 2
    rollout_steps: int = 0          # 0: the env's horizon
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    update_epochs: int = 2
    minibatch_size: int = 512
    lr: float = 1e-5                # at 3e-5 the first actor step (Adam's, about lr per weight) moved the
                                    # policy 3-4x past target_kl and lost a fifth of BC's success (README)
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    target_kl: float = 0.02         # an update epoch stops early once the approximate KL passes this (0: never)
    demo_lambda: float = 1.0        # lambda of eq. (5) at the first actor update
    demo_decay: float = 0.9         # lambda is multiplied by this after every iteration
    demo_batch: int = 128
    reward_scale: float = 0.1       # R_LLM is multiplied by this for learning (returns stay O(10))
    critic_warmup: int = 1          # first iterations update only the critic head: BC leaves it untrained, and
                                    # advantages (and L_E's encoder gradients) from a random critic would push
                                    # the cloned policy anywhere
    explore_std_scale: float = 0.3  # the BC policy's std (its residuals on the demos) is multiplied by this at
                                    # the start: at BC's std the sampled rollouts dropped lh1's PA success from
                                    # 0.48 (the mean) to 0.17, at 0.3x they kept 0.45 (README), so the policy
                                    # gradient sees the behaviour it is improving
    seed: int = 0
    device: str = "cpu"
    threads: int = 1                # torch threads of the update (the rollout uses 1: workers own the other cores)

    def __post_init__(self):
        if self.critic_warmup < 0:
            raise ValueError(f"DAPPOConfig.critic_warmup must be >= 0; got {self.critic_warmup!r}")
        for name in ("iterations", "num_envs", "update_epochs", "minibatch_size", "demo_batch", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"DAPPOConfig.{name} must be >= 1; got {getattr(self, name)!r}")
        if not 0 <= self.num_workers <= self.num_envs:
            raise ValueError(f"DAPPOConfig.num_workers must be in [0, num_envs={self.num_envs}]; got {self.num_workers!r}")
        if self.rollout_steps < 0:
            raise ValueError(f"DAPPOConfig.rollout_steps must be >= 0 (0: the horizon); got {self.rollout_steps!r}")
        for name in ("gamma", "gae_lambda", "demo_decay"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"DAPPOConfig.{name} must be in [0, 1]; got {getattr(self, name)!r}")
        for name in ("clip", "lr", "max_grad_norm", "reward_scale", "explore_std_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DAPPOConfig.{name} must be > 0; got {getattr(self, name)!r}")
        for name in ("vf_coef", "ent_coef", "demo_lambda", "target_kl"):
            if getattr(self, name) < 0:
                raise ValueError(f"DAPPOConfig.{name} must be >= 0; got {getattr(self, name)!r}")


@dataclass
class Rollout:
    """(T, N, ...) tensors of one iteration's experience, and the episodes that ended in it."""

    va: torch.Tensor
    progress: torch.Tensor
    r_now: torch.Tensor
    actions: torch.Tensor
    logp: torch.Tensor
    values: torch.Tensor
    rewards: torch.Tensor
    next_values: torch.Tensor
    ended: torch.Tensor
    episode_returns: list[float] = field(default_factory=list)
    episode_lengths: list[int] = field(default_factory=list)
    episode_pa_success: list[float] = field(default_factory=list)   # fraction of plan steps done at the end
    seconds: float = 0.0

    @property
    def steps(self) -> int:
        return int(self.rewards.numel())


def _tensors(obs: dict, windows: np.ndarray, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    # copies: the window buffer and the observation arrays are reused by the next step
    return (torch.tensor(windows, device=device), torch.tensor(obs["progress"], device=device),
            torch.tensor(obs["r_now"][:, 0], device=device))


@torch.inference_mode()
def collect_rollout(policy: TCAPolicy, venv: VectorEnv, seeds: list[int], steps: int, generator: torch.Generator,
                    reward_scale: float = 1.0, deterministic: bool = False) -> Rollout:
    """Resets every env with `seeds` and runs the policy for `steps` steps (sampling from the Gaussian, or
    its mean when `deterministic`)."""
    t0 = time.perf_counter()
    policy.eval()
    device = next(policy.parameters()).device
    obs, infos = venv.reset(seed=seeds)
    N, W = venv.num_envs, policy.config.window
    win = WindowBuffer(obs["va"], W)
    std = policy.log_std.exp()
    buf = {k: [] for k in ("va", "progress", "r_now", "actions", "logp", "values", "rewards", "next_values", "ended")}
    ep_ret, ep_len = np.zeros(N), np.zeros(N, dtype=int)
    out_ret, out_len, out_pa = [], [], []
    x = _tensors(obs, win.buf, device)
    mean, value = policy(*x)
    for _ in range(steps):
        noise = torch.zeros_like(mean) if deterministic else torch.randn(mean.shape, generator=generator).to(device)
        action = mean + std * noise
        logp = torch.distributions.Normal(mean, std).log_prob(action).sum(-1)
        obs2, reward, term, trunc, infos = venv.step(policy.env_action(action).cpu().numpy().astype(np.float64))
        ended = term | trunc
        # truncated episodes bootstrap from the value of their final observation (before the auto-reset)
        final_v = {}
        trunc_ids = np.flatnonzero(trunc & ~term)
        if len(trunc_ids):
            fo = [infos[i]["final_observation"] for i in trunc_ids]
            fw = np.stack([win.peek_with(i, o["va"]) for i, o in zip(trunc_ids, fo)])
            fx = (torch.as_tensor(fw, device=device), torch.as_tensor(np.stack([o["progress"] for o in fo]), device=device),
                  torch.as_tensor(np.array([o["r_now"][0] for o in fo]), device=device))
            final_v = dict(zip(trunc_ids.tolist(), policy(*fx)[1].tolist()))
        for k, v in zip(("va", "progress", "r_now"), x):
            buf[k].append(v)
        buf["actions"].append(action)
        buf["logp"].append(logp)
        buf["values"].append(value)
        buf["rewards"].append(torch.as_tensor(reward * reward_scale, dtype=torch.float32, device=device))
        buf["ended"].append(torch.as_tensor(ended, device=device))
        x = _tensors(obs2, win.push(obs2["va"], ended), device)
        mean, value = policy(*x)
        nv = value.clone()
        nv[torch.as_tensor(term, device=device)] = 0.0
        for i, v in final_v.items():
            nv[i] = v
        buf["next_values"].append(nv)
        ep_ret += reward
        ep_len += 1
        for i in np.flatnonzero(ended):
            done = infos[i]["final_info"]["pa_done"]
            out_ret.append(float(ep_ret[i]))
            out_len.append(int(ep_len[i]))
            out_pa.append(sum(done.values()) / max(len(done), 1))
            ep_ret[i], ep_len[i] = 0.0, 0
    return Rollout(**{k: torch.stack(v) for k, v in buf.items()}, episode_returns=out_ret, episode_lengths=out_len,
                   episode_pa_success=out_pa, seconds=time.perf_counter() - t0)


def _is_critic(name: str) -> bool:
    """Whether a parameter (of a `TCAPolicy`, or of an ensemble's member: ``members.<i>.``) is the critic head's."""
    if name.startswith("members."):
        name = name.split(".", 2)[2]
    return name.startswith("lh.critic.")


def update(policy: TCAPolicy, opt: torch.optim.Optimizer, ro: Rollout, demos: Samples, config: DAPPOConfig,
           lam: float, generator: torch.Generator, critic_only: bool = False) -> dict[str, float]:
    """One DA-PPO update on a rollout: L = L_E (eq. 4) * vf_coef + L_D (eq. 5) - ent_coef * entropy
    (`critic_only`: L_E alone)."""
    policy.train()
    adv, _ = gae(ro.rewards, ro.values, ro.next_values, ro.ended, config.gamma, config.gae_lambda)
    n = ro.steps
    flat = lambda t: t.reshape(n, *t.shape[2:])  # noqa: E731 - (T, N, ...) -> (T N, ...)
    b_va, b_prog, b_rn, b_act = flat(ro.va), flat(ro.progress), flat(ro.r_now), flat(ro.actions)
    b_logp, b_adv, b_r, b_nv = flat(ro.logp), flat(adv), flat(ro.rewards), flat(ro.next_values)
    sums = {"losses/policy_loss": 0.0, "losses/value_loss": 0.0, "losses/demo_loss": 0.0, "losses/entropy": 0.0,
            "losses/approx_kl": 0.0, "losses/clipfrac": 0.0}
    batches = 0
    stop = False
    for _ in range(config.update_epochs):
        if stop:
            break
        order = torch.randperm(n, generator=generator)
        for i in range(0, n, config.minibatch_size):
            mb = order[i:i + config.minibatch_size]
            mean, v = policy(b_va[mb], b_prog[mb], b_rn[mb])
            dist = policy.distribution(mean)
            logp = dist.log_prob(b_act[mb]).sum(-1)
            a = b_adv[mb]
            a = (a - a.mean()) / (a.std() + 1e-8) if len(a) > 1 else a
            pg_loss, kl, clipfrac = clipped_policy_loss(logp, b_logp[mb], a, config.clip)
            v_loss = encoder_value_loss(b_r[mb][:, None], v[:, None], b_nv[mb][:, None], config.gamma)
            d = demos.take(torch.randint(len(demos), (config.demo_batch,), generator=generator))
            # the warm-up applies L_E alone: no forward pass for a demo loss it would drop (the draw above stays,
            # so the random stream is the same either way)
            d_loss = (torch.zeros(()) if critic_only else
                      demo_loss(policy(d.va, d.progress, d.r_now)[0], policy.normalize_action(d.action), lam))
            entropy = dist.entropy().sum(-1).mean()
            loss = config.vf_coef * v_loss
            if not critic_only:
                loss = loss + pg_loss + d_loss - config.ent_coef * entropy
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if critic_only:   # only the critic head learns: the shared encoder stays as BC left it
                for name, p in policy.named_parameters():
                    if not _is_critic(name):
                        p.grad = None
            torch.nn.utils.clip_grad_norm_([p for p in policy.parameters() if p.grad is not None],
                                           config.max_grad_norm)
            opt.step()
            for k, val in zip(sums, (pg_loss, v_loss, d_loss, entropy, kl, clipfrac)):
                sums[k] += float(val.detach())
            batches += 1
            if config.target_kl and not critic_only and float(kl) > config.target_kl:
                stop = True   # CleanRL's target_kl: this rollout has moved the policy far enough
                break
    return {k: v / batches for k, v in sums.items()}


@dataclass
class DAPPOResult:
    history: list[dict[str, float]] = field(default_factory=list)
    resumed_from_iteration: int = 0
    global_step: int = 0


def iteration_seeds(config: DAPPOConfig, iteration: int) -> list[int]:
    return [config.seed * 1_000_003 + iteration * config.num_envs + i for i in range(config.num_envs)]


def train_dappo(policy: TCAPolicy, env_spec: PolicyEnvSpec, demos: Samples, config: DAPPOConfig,
                state_path: str | Path, key: str, metrics: Callable[[dict[str, float], int], None] | None = None,
                on_iteration_end: Callable[[int], None] | None = None) -> DAPPOResult:
    """Fine-tunes `policy` (from its BC weights) in place; resumes from `state_path` if it holds run `key`."""
    device = torch.device(config.device)
    policy.to(device)
    demos_d = demos.to(device)
    opt = torch.optim.Adam(policy.parameters(), lr=config.lr, eps=1e-5)
    gen = torch.Generator().manual_seed(config.seed)
    result = DAPPOResult()
    start = 0
    state = resume_state(state_path, key)
    if state is not None:
        restore_training(state, policy, opt, gen)
        result.history, result.global_step = state["history"], state["global_step"]
        start = result.resumed_from_iteration = state["iteration"]
        log.info("DA-PPO resumes after iteration %d from %s", start, state_path)
    else:   # a fresh start from the BC weights (a resumed state already holds the scaled std)
        with torch.no_grad():
            policy.log_std.add_(math.log(config.explore_std_scale))
    if start >= config.iterations:
        return result
    steps = config.rollout_steps or env_spec.horizon
    with VectorEnv(env_spec, config.num_envs, config.num_workers) as venv:
        for it in tqdm(range(start, config.iterations), desc="DA-PPO iterations", initial=start,
                       total=config.iterations, leave=False):
            t0 = time.perf_counter()
            with torch_threads(1):   # rollout: the other core steps the worker's envs
                ro = collect_rollout(policy, venv, iteration_seeds(config, it), steps, gen, config.reward_scale)
            warmup = it < config.critic_warmup
            lam = config.demo_lambda * config.demo_decay ** max(0, it - config.critic_warmup)
            with torch_threads(config.threads):
                losses = update(policy, opt, ro, demos_d, config, lam, gen, critic_only=warmup)
            result.global_step += ro.steps
            seconds = time.perf_counter() - t0
            if warmup:   # only the critic learned: the actor's losses were not applied
                losses = {k: v for k, v in losses.items() if k == "losses/value_loss"}
            row = {"iteration": it + 1, "global_step": result.global_step, **losses,
                   "charts/episodic_return": float(np.mean(ro.episode_returns)) if ro.episode_returns else 0.0,
                   "charts/episodic_length": float(np.mean(ro.episode_lengths)) if ro.episode_lengths else 0.0,
                   "charts/pa_success": float(np.mean(ro.episode_pa_success)) if ro.episode_pa_success else 0.0,
                   "charts/demo_lambda": 0.0 if warmup else lam, "charts/learning_rate": config.lr,
                   "charts/SPS": ro.steps / seconds, "charts/rollout_SPS": ro.steps / ro.seconds}
            result.history.append(row)
            save_atomic(training_state(key, iteration=it + 1, global_step=result.global_step,
                                       policy=policy.state_dict(), optimizer=opt.state_dict(), rng=rng_state(gen),
                                       history=result.history), state_path)
            if metrics is not None:
                metrics({k: v for k, v in row.items() if "/" in k}, result.global_step)
            log.info("DA-PPO iteration %d: return %.1f, PA success %.2f, %.0f steps/s", it + 1,
                     row["charts/episodic_return"], row["charts/pa_success"], row["charts/SPS"])
            if on_iteration_end is not None:
                on_iteration_end(it + 1)
    return result
