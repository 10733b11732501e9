"""Behavior cloning of the TCA policy on LH_demo (the offline phase): the Gaussian mean regressed on the
demonstrated task-space commands, a held-out split of whole episodes for the validation loss, a checkpoint
after every epoch, and a resumed run that equals an uninterrupted one."""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from tqdm import tqdm

from maptca.policy.tca import TCAPolicy
from maptca.train.checkpoint import (restore_training, resume_state, rng_state, save_atomic, torch_threads,
                                     training_state)
from maptca.train.demos import Samples
from maptca.train.losses import demo_loss

log = logging.getLogger(__name__)

MetricsSink = Callable[[dict[str, float], int], None]
LOG_STD_RANGE = (math.log(0.1), math.log(1.0))   # normalised units: PPO explores at the BC residual, within this


@dataclass
class BCConfig:
    """Behavior-cloning hyperparameters."""

    epochs: int = 15
    batch_size: int = 256
    lr: float = 3e-4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    obs_noise: float = 0.3     # Gaussian noise on physical VA inputs, in units of each feature's std (robust to drift)
    ema_decay: float = 0.0     # the policy kept is an exponential moving average of the weights over the steps
                               # with this decay (0: the last step's weights)
    seed: int = 0
    device: str = "cpu"
    threads: int = 1    # torch threads (2 is ~25% faster on an idle 2-core machine, several times slower on a busy one)

    def __post_init__(self):
        for name in ("epochs", "batch_size", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"BCConfig.{name} must be >= 1; got {getattr(self, name)!r}")
        for name in ("lr", "grad_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"BCConfig.{name} must be > 0; got {getattr(self, name)!r}")
        for name in ("weight_decay", "obs_noise"):
            if getattr(self, name) < 0:
                raise ValueError(f"BCConfig.{name} must be >= 0; got {getattr(self, name)!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"BCConfig.ema_decay must be in [0, 1); got {self.ema_decay!r}")


@dataclass
class BCResult:
    history: list[dict[str, float]] = field(default_factory=list)   # one row per epoch
    resumed_from_epoch: int = 0

    @property
    def final(self) -> dict[str, float]:
        return self.history[-1]


def bc_loss(policy: TCAPolicy, batch: Samples) -> torch.Tensor:
    """The squared error of the Gaussian's mean (eq. 5's demonstration term with lambda 1); NaN action entries
    are unlabelled and add nothing (DAgger corrections label only the acting arm: `maptca.train.dagger`)."""
    mean, _ = policy(batch.va, batch.progress, batch.r_now)
    target = policy.normalize_action(batch.action)
    labelled = ~torch.isnan(target)   # where everything is labelled, the same values as the plain demo loss
    return demo_loss(torch.where(labelled, mean, 0.0), torch.where(labelled, target, 0.0), 1.0)


@torch.no_grad()
def evaluate_loss(policy: TCAPolicy, samples: Samples, batch_size: int = 1024) -> float:
    if len(samples) == 0:
        return float("nan")
    policy.eval()
    total = 0.0
    for i in range(0, len(samples), batch_size):
        b = samples.take(slice(i, i + batch_size))
        total += float(bc_loss(policy, b)) * len(b)
    return total / len(samples)


def run_key(config: BCConfig, *inputs: str) -> str:
    """Identifies one training run: a resumed state is used only by the run with the same config and inputs."""
    return hashlib.sha256(json.dumps([asdict(config), *inputs], sort_keys=True).encode()).hexdigest()[:16]


def train_bc(policy: TCAPolicy, train: Samples, val: Samples, config: BCConfig, state_path: str | Path,
             key: str, metrics: MetricsSink | None = None,
             on_epoch_end: Callable[[int], None] | None = None) -> BCResult:
    """Trains `policy` in place; resumes from `state_path` when it holds the state of run `key`.

    Args:
        train, val: windowed samples (val may be empty).
        state_path: the training-state file (written after every epoch, atomically).
        key: the run's identity (`run_key`).
        metrics: called with each epoch's metrics and the epoch number.
        on_epoch_end: called after each epoch's checkpoint (tests interrupt training from it).
    """
    with torch_threads(config.threads):
        return _train_bc(policy, train, val, config, state_path, key, metrics, on_epoch_end)


def _train_bc(policy, train, val, config, state_path, key, metrics, on_epoch_end) -> BCResult:
    device = torch.device(config.device)
    policy.to(device)
    train_d, val_d = train.to(device), val.to(device)
    opt = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    gen = torch.Generator().manual_seed(config.seed)
    ema = (AveragedModel(policy, multi_avg_fn=get_ema_multi_avg_fn(config.ema_decay))
           if config.ema_decay else None)
    kept = ema.module if ema is not None else policy   # what is validated and returned
    result = BCResult()
    start = 0
    state = resume_state(state_path, key)
    if state is not None:
        restore_training(state, policy, opt, gen)
        if ema is not None:
            ema.load_state_dict(state["ema"])
        result.history = state["history"]
        start = result.resumed_from_epoch = state["epoch"]
        log.info("BC resumes after epoch %d from %s", start, state_path)
    first_loss = evaluate_loss(policy, train_d) if start == 0 else result.history[0]["initial_train_loss"]
    for epoch in tqdm(range(start, config.epochs), desc="BC epochs", initial=start, total=config.epochs,
                      leave=False):
        policy.train()
        order = torch.randperm(len(train_d), generator=gen)
        total, n = 0.0, 0
        for i in range(0, len(order), config.batch_size):
            b = train_d.take(order[i:i + config.batch_size].to(device))
            if config.obs_noise > 0:
                noise = torch.randn(b.va.shape, generator=gen).to(device)
                scale = config.obs_noise * policy.va_std * policy.va_noise_mask
                b = Samples(b.va + scale * noise, b.progress, b.r_now, b.action)
            loss = bc_loss(policy, b)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), config.grad_clip)
            opt.step()
            if ema is not None:
                ema.update_parameters(policy)
            total += float(loss.detach()) * len(b)
            n += len(b)
        row = {"epoch": epoch + 1, "losses/bc_train_loss": total / n, "losses/bc_val_loss": evaluate_loss(kept, val_d),
               "initial_train_loss": first_loss}
        result.history.append(row)
        save_atomic(training_state(key, epoch=epoch + 1, policy=policy.state_dict(), optimizer=opt.state_dict(),
                                   rng=rng_state(gen), history=result.history,
                                   **({"ema": ema.state_dict()} if ema is not None else {})), state_path)
        if metrics is not None:
            metrics({k: v for k, v in row.items() if k.startswith("losses/")}, epoch + 1)
        if on_epoch_end is not None:
            on_epoch_end(epoch + 1)
    if ema is not None:
        policy.load_state_dict(ema.module.state_dict())
    set_exploration_from_residuals(policy, train_d)
    return result


@torch.no_grad()
def set_exploration_from_residuals(policy: TCAPolicy, samples: Samples) -> None:
    """Sets the Gaussian's log std to the BC residual per action dim (clamped): DA-PPO then explores about as
    far as the demos vary around the cloned mean. Unlabelled (NaN) action entries are left out."""
    policy.eval()
    res = []
    for i in range(0, len(samples), 1024):
        b = samples.take(slice(i, i + 1024))
        res.append(policy(b.va, b.progress, b.r_now)[0] - policy.normalize_action(b.action))
    res = torch.cat(res)
    if torch.isnan(res).any():
        std = torch.stack([col[~torch.isnan(col)].std() for col in res.T])
    else:
        std = res.std(dim=0)
    std = std.nan_to_num(1e-6).clamp_min(1e-6)
    policy.log_std.copy_(std.log().clamp(*LOG_STD_RANGE))
