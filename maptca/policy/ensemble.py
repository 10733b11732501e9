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
actions, with its own learned log std (DA-PPO's exploration).

"by_step" routes instead of combining: each arm is driven by the member its active plan step is assigned to
(`routes`), so that one policy can do a step the others cannot without doing their steps. Why: a policy that
sees its pushing hand (`TCAConfig.push_hands`) closed lh2's drawer in 44 of the 52 test episodes that reached
it, where the stage's best policy closed it in none, but its other steps were worse (docs/experiments.md, "The
whole stage with the hand"). Its members may differ in `push_hands` alone: the ensemble's env then builds the
frame with the hands, and a member without them reads the frame without its last `PUSH_HAND_FEATURES`."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from maptca.policy.action import PER_ARM
from maptca.policy.config import TCAConfig
from maptca.policy.tca import TCAPolicy
from maptca.sim.robot import ARMS


BLEND_RULES = ("mean", "medoid")        # the rules that combine every member's command for every step
COMBINE_RULES = BLEND_RULES + ("by_step",)
PUSH_HAND_FEATURES = 3 * len(ARMS)   # what `push_hands` adds to the end of a VA frame (`VAFeatures`)
# the fields a member with the pushing hands may differ in from one without (its frame and demo tokens are wider,
# and the push expert reads only what a push depends on: `push_expert_ignored`)
PUSH_HAND_FIELDS = ("push_hands", "va_dim", "demo_token_dim", "va_ignored")


class TCAEnsemble(nn.Module):
    """Members: two or more `TCAPolicy`s with the same `TCAConfig` (the same window, VA and plan sizes), but for
    `push_hands` (`PUSH_HAND_FIELDS`).

    combine: "mean", the members' commands averaged; "medoid", per arm the command of the member nearest the
    others (the least sum of distances in the first member's normalised action space; the earliest of a tie), so
    that where one member starts a step and the others still wait, the arm follows the majority instead of a
    blend of the two (with two members: the first's); "by_step", per arm the command of the member that
    `routes` assigns the arm's active plan row to (routes: a member index per plan row, row_arms: the arm index,
    `ARMS` order, of each plan row; both max_plan_steps long), member 0's while the arm has no active row."""

    def __init__(self, members: Sequence[TCAPolicy], combine: str = "mean", routes: Sequence[int] = (),
                 row_arms: Sequence[int] = ()):
        super().__init__()
        members = list(members)
        if len(members) < 2:
            raise ValueError(f"TCAEnsemble needs at least 2 members; got {len(members)}")
        if combine not in COMBINE_RULES:
            raise ValueError(f"TCAEnsemble combine must be one of {COMBINE_RULES}; got {combine!r}")
        self.combine = combine
        first = members[0].config.to_dict()
        for i, m in enumerate(members[1:], 1):
            mine = m.config.to_dict()
            hands = mine.get("push_hands", False) != first.get("push_hands", False)
            for k in sorted(set(mine) | set(first)):
                if first.get(k) != mine.get(k) and not (hands and k in PUSH_HAND_FIELDS):
                    raise ValueError(f"TCAEnsemble members must share one TCAConfig (but for push_hands); member "
                                     f"{i} has {k}={mine.get(k)!r} where member 0 has {first.get(k)!r}")
        widest = max(members, key=lambda m: m.config.va_dim)
        for i, m in enumerate(members):
            if m.config.va_dim not in (widest.config.va_dim, widest.config.va_dim - PUSH_HAND_FEATURES):
                raise ValueError(f"TCAEnsemble member {i} has va_dim {m.config.va_dim}; with push_hands it must be "
                                 f"{widest.config.va_dim - PUSH_HAND_FEATURES} (the frame without the pushing hands)")
        self._config = widest.config   # the env builds the frame the widest member reads
        self.members = nn.ModuleList(members)
        self.log_std = nn.Parameter(members[0].log_std.detach().clone())
        S = members[0].config.max_plan_steps
        if combine == "by_step":
            if len(routes) != S or len(row_arms) != S:
                raise ValueError(f"TCAEnsemble by_step needs routes and row_arms of one entry per plan row "
                                 f"(max_plan_steps {S}); got {len(routes)} and {len(row_arms)}")
            if any(not 0 <= r < len(members) for r in routes):
                raise ValueError(f"TCAEnsemble routes must be member indices in [0, {len(members)}); got "
                                 f"{list(routes)}")
            if any(not 0 <= a < len(ARMS) for a in row_arms):
                raise ValueError(f"TCAEnsemble row_arms must be arm indices in [0, {len(ARMS)}); got {list(row_arms)}")
            # buffers, so that the policy file and the evaluation cache's digest hold the routing
            self.register_buffer("routes", torch.as_tensor(list(routes), dtype=torch.long))
            self.register_buffer("row_arms", torch.as_tensor(list(row_arms), dtype=torch.long))
        elif len(routes) or len(row_arms):
            raise ValueError(f"TCAEnsemble routes and row_arms apply to combine 'by_step' only; got {combine!r}")

    @property
    def config(self) -> TCAConfig:
        """The config of the widest member: the frame its env builds and its demos are read with."""
        return self._config

    @property
    def member_configs(self) -> list[TCAConfig]:
        return [m.config for m in self.members]

    @property
    def plan_steps(self) -> int:
        return self.members[0].plan_steps

    def forward(self, va: torch.Tensor, progress: torch.Tensor | None = None, r_now: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """As `TCAPolicy.forward`: the members' env commands combined (`combine`), in the first member's
        normalised action space (B, A), and the mean of their values (B,)."""
        commands, values = [], []
        for i, m in enumerate(self.members):
            mean, value = m(va[..., :m.config.va_dim], progress, r_now)   # without the hands it has no use for
            # the first member's mean is in its own space already: converted there and back, it would differ in
            # the last bits, and a closed loop makes episodes of that (a routed arm would not act as the member)
            commands.append(mean if i == 0 else self.normalize_action(m.env_action(mean)))
            values.append(value)
        z = torch.stack(commands)   # (members, B, A)
        value = torch.stack(values).mean(0)
        if self.combine == "mean":
            return z.mean(0), value
        arms = z.reshape(*z.shape[:2], -1, PER_ARM)                                 # (members, B, arms, PER_ARM)
        if self.combine == "by_step":
            pick = self._routed(progress)                                          # (B, arms)
        else:
            spread = (arms[:, None] - arms[None]).norm(dim=-1).sum(1)              # (members, B, arms)
            pick = spread.argmin(0)                                                # (B, arms)
        chosen = arms.gather(0, pick[None, ..., None].expand(1, *arms.shape[1:]))[0]
        return chosen.reshape(z.shape[1:]), value

    def _routed(self, progress: torch.Tensor) -> torch.Tensor:
        """(B, arms) the member that drives each arm: its active plan row's route (the first active row of the
        arm, as `maptca.policy.features.active_row` reads it), member 0 where the arm has none."""
        active = progress[..., 1] > 0.5                                              # (B, S)
        pick = torch.zeros(progress.shape[0], len(ARMS), dtype=torch.long, device=progress.device)
        for arm in range(len(ARMS)):
            mine = active & (self.row_arms == arm)                                   # (B, S)
            first = mine.int().argmax(dim=1)                                         # the first active row
            pick[:, arm] = torch.where(mine.any(dim=1), self.routes[first], 0)
        return pick

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return self.members[0].normalize_action(action)

    def env_action(self, z: torch.Tensor) -> torch.Tensor:
        return self.members[0].env_action(z)

    def distribution(self, mean: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))
