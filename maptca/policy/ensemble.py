"""An ensemble of TCA policies of one LH task: the env command combines the members' commands (their mean, or
per arm the medoid member's).

Why: a cloned policy's closed loop compounds its own errors, and two trainings of one task (another seed, another
DAgger chain) err on different scenes. Averaging their commands keeps what they agree on and damps where one of
them strays: lh4's BC policy (0.569 on 100 test scenes) and its plain DAgger chain (0.524) scored 0.620 as a
pair. Where each member times a step its own way, the mean of two timings is neither, and the ensembles of the
three best re-validated candidates scored under the best of them on lh2, lh3 and lh4 (docs/experiments.md,
"Ensembles of candidates"): so the stage keeps one only where it validates higher (`validate_ensembles`).

The members stay whole TCA policies (each its own VA and action normalisation, plan and demo buffers); the
ensemble presents the interface of one (`TCAPolicy`'s forward, action normalisation and Gaussian), so the
evaluation, the recordings and DA-PPO run it unchanged. Its Gaussian is over the first member's normalised
actions, with its own learned log std (DA-PPO's exploration)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from maptca.policy.action import PER_ARM
from maptca.policy.config import TCAConfig
from maptca.policy.tca import TCAPolicy


COMBINE_RULES = ("mean", "medoid")


class TCAEnsemble(nn.Module):
    """Members: two or more `TCAPolicy`s with the same `TCAConfig` (the same window, VA and plan sizes).

    combine: "mean", the members' commands averaged; "medoid", per arm the command of the member nearest the
    others (the least sum of distances in the first member's normalised action space; the earliest of a tie), so
    that where one member starts a step and the others still wait, the arm follows the majority instead of a
    blend of the two (with two members: the first's)."""

    def __init__(self, members: Sequence[TCAPolicy], combine: str = "mean"):
        super().__init__()
        members = list(members)
        if len(members) < 2:
            raise ValueError(f"TCAEnsemble needs at least 2 members; got {len(members)}")
        if combine not in COMBINE_RULES:
            raise ValueError(f"TCAEnsemble combine must be one of {COMBINE_RULES}; got {combine!r}")
        self.combine = combine
        first = members[0].config.to_dict()
        for i, m in enumerate(members[1:], 1):
            for k, v in m.config.to_dict().items():
                if first.get(k) != v:
                    raise ValueError(f"TCAEnsemble members must share one TCAConfig; member {i} has {k}={v!r} "
                                     f"where member 0 has {first.get(k)!r}")
        self.members = nn.ModuleList(members)
        self.log_std = nn.Parameter(members[0].log_std.detach().clone())

    @property
    def config(self) -> TCAConfig:
        return self.members[0].config

    @property
    def plan_steps(self) -> int:
        return self.members[0].plan_steps

    def forward(self, va: torch.Tensor, progress: torch.Tensor | None = None, r_now: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """As `TCAPolicy.forward`: the members' env commands combined (`combine`), in the first member's
        normalised action space (B, A), and the mean of their values (B,)."""
        commands, values = [], []
        for m in self.members:
            mean, value = m(va, progress, r_now)
            commands.append(self.normalize_action(m.env_action(mean)))
            values.append(value)
        z = torch.stack(commands)   # (members, B, A)
        value = torch.stack(values).mean(0)
        if self.combine == "mean":
            return z.mean(0), value
        arms = z.reshape(*z.shape[:2], -1, PER_ARM)                                 # (members, B, arms, PER_ARM)
        spread = (arms[:, None] - arms[None]).norm(dim=-1).sum(1)                  # (members, B, arms)
        pick = spread.argmin(0)                                                    # (B, arms)
        chosen = arms.gather(0, pick[None, ..., None].expand(1, *arms.shape[1:]))[0]
        return chosen.reshape(z.shape[1:]), value

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return self.members[0].normalize_action(action)

    def env_action(self, z: torch.Tensor) -> torch.Tensor:
        return self.members[0].env_action(z)

    def distribution(self, mean: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))
