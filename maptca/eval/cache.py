"""Evaluation results kept on disk under a key of everything that determines them, so that one policy is
never evaluated twice on the same episodes: `make run` evaluates MAP-TCA's DA-PPO checkpoint once, in its
training asset's check, and ``eval_report`` reads that result when it asks for the same seeds.

The key is a sha256 of the policy's weights (its action std only where the evaluation samples) and sizes, the
env spec with its defaults resolved (task, objects, plan and reward, horizon), the seeds, the action mode (mean
or sampled), the torch device type, the machine (`maptca.host.host_tags`: the CPU, the instruction set torch's
kernels use, the numeric stack's versions, whose float results differ in the last bits, which a closed loop can
turn into another outcome), and the source of the code an evaluation runs (`EVALUATION_MODULES` and every
``maptca`` module they import, `maptca.sources`) plus the robot models: a change to that code is a miss, never a
stale hit, and a cache copied to another machine is evaluated again there. A change elsewhere (the training, the
planner, the reports) keeps the evaluations of policies whose weights it did not change.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import asdict
from functools import lru_cache
from pathlib import Path

import numpy as np

from maptca.eval.rollout import EvalResult
from maptca.host import host_tags
from maptca.io_utils import atomic_write_text, files_digest
from maptca.policy.ensemble import TCAEnsemble
from maptca.policy.runtime import PolicyEnvSpec
from maptca.policy.tca import TCAPolicy
from maptca.sim.scene import models_dir
from maptca.sources import closure_files

# what an evaluation runs: the episodes' loop, the policies (one or an ensemble), the env around them
EVALUATION_MODULES = ("maptca.eval.rollout", "maptca.policy.tca", "maptca.policy.ensemble", "maptca.policy.runtime")


@lru_cache(maxsize=1)
def source_digest() -> str:
    """sha256 of the source files of `EVALUATION_MODULES` and of what they import (`module_closure`), and of every
    robot model file (names and contents)."""
    files = closure_files(*EVALUATION_MODULES)
    for path in models_dir().glob("**/*"):
        if path.is_file() and "__pycache__" not in path.parts:
            files[f"robot_models/{path.relative_to(models_dir()).as_posix()}"] = path
    return files_digest(files)


def policy_digest(policy: TCAPolicy, with_std: bool = True) -> str:
    """sha256 of the policy's sizes and of every parameter and buffer (a saved and reloaded policy hashes the same),
    and of an ensemble's combining rule (the same members combined otherwise act otherwise). Without `with_std`
    the Gaussian's log std (the policy's and an ensemble's members') is left out: the mean does not read it."""
    rule = {"combine": policy.combine} if isinstance(policy, TCAEnsemble) else {}
    digest = hashlib.sha256(json.dumps({**policy.config.to_dict(), **rule}, sort_keys=True).encode())
    for name, tensor in sorted(policy.state_dict().items()):
        if not with_std and name.split(".")[-1] == "log_std":
            continue
        t = tensor.detach().to("cpu").contiguous()
        digest.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode() + t.numpy().tobytes())
    return digest.hexdigest()


def evaluation_key(policy: TCAPolicy, spec: PolicyEnvSpec, seeds: Sequence[int], deterministic: bool) -> str:
    device = next(policy.parameters()).device.type
    # a deterministic evaluation runs the Gaussian's mean, so its std is not in the key: BC's final std (set from
    # its residuals after training) or DA-PPO's exploration scale do not make an evaluated policy a new one
    weights = policy_digest(policy, with_std=not deterministic)
    blob = json.dumps({"policy": weights, "spec": asdict(spec.resolved()),
                       "seeds": [int(s) for s in seeds], "deterministic": deterministic, "device": device,
                       "host": host_tags(), "source": source_digest()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def load_result(cache_dir: str | Path, key: str) -> EvalResult | None:
    """The stored result of `key`, or None (none stored, or an unreadable file: then it is evaluated again)."""
    path = Path(cache_dir) / f"{key}.json"
    try:
        d = json.loads(path.read_text())
        return EvalResult(d["plan_keys"], d["seeds"], np.array(d["done"], bool).reshape(len(d["seeds"]), -1),
                          np.array(d["returns"], float), np.array(d["lengths"], int), np.array(d["unstable"], bool))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def store_result(cache_dir: str | Path, key: str, result: EvalResult) -> None:
    """Writes `result` under `key` atomically."""
    atomic_write_text(Path(cache_dir) / f"{key}.json", json.dumps({
        "plan_keys": result.plan_keys, "seeds": result.seeds, "done": result.done.tolist(),
        "returns": result.returns.tolist(), "lengths": result.lengths.tolist(),
        "unstable": result.unstable.tolist()}))
