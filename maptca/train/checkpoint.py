"""Checkpoints: the policy file (config, weights, metadata) and the training state that makes a resumed run
equal an uninterrupted one (optimizer, step, history, random generators). Every write is atomic: a temp file
in the same folder, then a rename, so a run killed mid-write leaves the previous checkpoint."""

from __future__ import annotations

import logging
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

from maptca.host import host_tags
from maptca.policy.config import TCAConfig
from maptca.policy.ensemble import TCAEnsemble
from maptca.policy.tca import TCAPolicy


FORMAT = "maptca.tca/2"   # /2: action normalisation and the BC noise mask are buffers

log = logging.getLogger(__name__)


@contextmanager
def torch_threads(n: int):
    """Torch's intra-op thread count set to `n` for the block, restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be read or does not belong to this run."""


def save_atomic(payload: dict[str, Any], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(payload, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_file(path: str | Path) -> dict[str, Any]:
    try:
        return torch.load(Path(path), map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file is reported the same way
        raise CheckpointError(f"checkpoint {str(path)!r} cannot be read ({type(e).__name__}: {e}); it is corrupted "
                              "or truncated: delete it to start that training over") from None


def policy_payload(policy: TCAPolicy | TCAEnsemble, meta: dict[str, Any]) -> dict[str, Any]:
    """The policy file's contents; an ensemble's also name its members' configs, how it combines their commands
    and, routed by plan step, its routes (in its weights: they are buffers)."""
    members = ({"members": len(policy.members), "combine": policy.combine,
                "member_configs": [c.to_dict() for c in policy.member_configs]}
               if isinstance(policy, TCAEnsemble) else {})
    return {"format": FORMAT, "config": policy.config.to_dict(), **members,
            "state_dict": {k: v.detach().cpu() for k, v in policy.state_dict().items()}, "meta": meta}


def save_policy(policy: TCAPolicy | TCAEnsemble, path: str | Path, meta: dict[str, Any]) -> Path:
    return save_atomic(policy_payload(policy, meta), path)


def load_policy(path: str | Path, device: str = "cpu") -> tuple[TCAPolicy | TCAEnsemble, dict[str, Any]]:
    """A saved policy or ensemble of policies (weights and context buffers) and its metadata."""
    payload = load_file(path)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{str(path)!r} is not a TCA policy file of format {FORMAT!r} (found {found!r}): "
                              "rematerialize the checkpoint that wrote it")
    try:
        config = TCAConfig(**payload["config"])
        members = payload.get("members")
        if members is None:
            policy = TCAPolicy(config)
        else:   # files written before members could differ (push_hands) hold the one config
            configs = [TCAConfig(**c) for c in payload.get("member_configs", [payload["config"]] * members)]
            state = payload["state_dict"]
            policy = TCAEnsemble([TCAPolicy(c) for c in configs], payload["combine"],
                                 state["routes"].tolist() if "routes" in state else (),
                                 state["row_arms"].tolist() if "row_arms" in state else ())
        policy.load_state_dict(payload["state_dict"])
    except (TypeError, ValueError, RuntimeError, KeyError) as e:
        raise CheckpointError(f"policy file {str(path)!r} does not match this code's TCA policy "
                              f"({type(e).__name__}: {e})") from None
    return policy.to(device), payload["meta"]


def rng_state(generator: torch.Generator) -> dict[str, Any]:
    return {"generator": generator.get_state(), "torch": torch.get_rng_state()}


def set_rng_state(generator: torch.Generator, state: dict[str, Any]) -> None:
    generator.set_state(state["generator"])
    torch.set_rng_state(state["torch"])


def restore_training(state: dict[str, Any], policy: TCAPolicy, optimizer: torch.optim.Optimizer,
                     generator: torch.Generator) -> None:
    """Loads a training state's weights, optimizer and random generators into the live objects."""
    policy.load_state_dict(state["policy"])
    optimizer.load_state_dict(state["optimizer"])
    set_rng_state(generator, state["rng"])


def training_state(run_key: str, **fields: Any) -> dict[str, Any]:
    """A training state's payload: the run it belongs to, the machine that wrote it, and `fields`."""
    return {"run_key": run_key, "host": host_tags(), **fields}


def resume_state(path: str | Path, run_key: str) -> dict[str, Any] | None:
    """The training state at `path` if it belongs to the run `run_key` (same inputs and config), else None.

    A state written on another kind of CPU (or numeric stack) is still resumed, with a warning: the work is
    kept, but the run then goes on as another draw would, not as the uninterrupted run (`maptca.host`)."""
    path = Path(path)
    if not path.exists():
        return None
    state = load_file(path)
    if state.get("run_key") != run_key:
        return None
    written_on, here = state.get("host"), host_tags()
    if written_on is not None and written_on != here:
        differs = {k: (written_on.get(k), v) for k, v in here.items() if written_on.get(k) != v}
        log.warning("%s was written on another machine (%s): the resumed run will not equal an uninterrupted "
                    "run on either; delete the file to train from scratch here", path,
                    ", ".join(f"{k} {a!r} there, {b!r} here" for k, (a, b) in sorted(differs.items())))
    return state
