"""The TCA policy's sizes: one dataclass, validated on construction (LeRobot's config style)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from maptca.policy.features import release_containers


@dataclass
class TCAConfig:
    """Sizes of the Temporal-Context Action policy.

    Attributes:
        va_dim: features of one VA frame (robot state, object poses, hand poses, time), F.
        action_dim: the action space (20: per arm a target pose and a closure, `maptca.policy.action`).
        plan_token_dim: static features of one LH_plan token (step text embedding, arm, PA), P.
        progress_dim: dynamic R_LLM(o_t) features per plan token (done, active, shaped term).
        demo_token_dim: static features of one LH_demo keyframe token, D.
        max_plan_steps: plan tokens (padded and masked beyond the plan's length), S.
        demo_tokens: LH_demo keyframes, K.
        window: VA frames the LH context encoder attends over, W.
        d_model, n_heads, ff_dim: transformer width, heads and feed-forward width.
        lh_layers, pa_layers: self-attention layers of the LH and primitive context encoders.
        dropout: dropout in every attention block.
        init_log_std: log std of the Gaussian head before BC sets it from the demos' residuals.
        use_context: False drops the primitive context (plan and demo): the policy then sees observations only
            (the DA-MAT baseline's ablation).
        push_hands: the VA frame holds the hand of each arm that pushes while it pushes
            (`maptca.policy.features.VAFeatures`); its env and its demos are featurised to match.
        hide_pushed: the VA frame hides the poses of what a free push moves while it pushes (`pushed_bodies`).
        release_hands: the containers (`MOVABLE_CONTAINERS`: "tray", "drawer") on whose releases the VA frame
            holds the releasing arm's hand closure (`VAFeatures`, `gentle_release_rows`); () none. True, as older
            checkpoints hold it, is both.
        va_ignored: VA features (indices into a frame) the policy does not read: each is taken as its demos' mean
            (0 once normalised). The push expert's (`maptca.policy.features.push_expert_ignored`).
    """

    va_dim: int
    action_dim: int = 20
    plan_token_dim: int = 396
    progress_dim: int = 3
    demo_token_dim: int = 0
    max_plan_steps: int = 16
    demo_tokens: int = 16
    window: int = 8
    d_model: int = 64
    n_heads: int = 4
    ff_dim: int = 128
    lh_layers: int = 1
    pa_layers: int = 1
    dropout: float = 0.0
    init_log_std: float = -1.0
    use_context: bool = True
    push_hands: bool = False
    hide_pushed: bool = False
    release_hands: tuple[str, ...] = ()
    va_ignored: tuple[int, ...] = ()

    def __post_init__(self):
        positive = ("va_dim", "action_dim", "plan_token_dim", "progress_dim", "max_plan_steps", "demo_tokens",
                    "window", "d_model", "n_heads", "ff_dim", "lh_layers", "pa_layers")
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"TCAConfig.{name} must be a positive integer; got {value!r}")
        for name in ("demo_token_dim",):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"TCAConfig.{name} must be a non-negative integer; got {value!r}")
        if self.d_model % self.n_heads:
            raise ValueError(f"TCAConfig.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"TCAConfig.dropout must be in [0, 1); got {self.dropout!r}")
        if self.use_context and self.demo_token_dim < 1:
            raise ValueError(f"TCAConfig.demo_token_dim must be >= 1 when use_context is set; got "
                             f"{self.demo_token_dim!r}")
        check_push_options(self.push_hands, self.hide_pushed)
        self.release_hands = release_containers("TCAConfig.release_hands", self.release_hands)
        ignored = self.va_ignored
        if isinstance(ignored, (str, bytes)) or not isinstance(ignored, (list, tuple)) or any(
                not isinstance(k, int) or isinstance(k, bool) or not 0 <= k < self.va_dim for k in ignored) \
                or len(set(ignored)) < len(ignored):
            raise ValueError(f"TCAConfig.va_ignored must be distinct feature indices in [0, va_dim {self.va_dim}); "
                             f"got {ignored!r}")
        self.va_ignored = tuple(sorted(ignored))

    def to_dict(self) -> dict:
        out = {**asdict(self), "release_hands": list(self.release_hands), "va_ignored": list(self.va_ignored)}
        # added later: left out at their defaults, so that older run keys and files still hold
        for name in ("push_hands", "hide_pushed", "release_hands", "va_ignored"):
            if not out[name]:
                del out[name]
        return out


def check_push_options(push_hands: bool, hide_pushed: bool) -> None:
    """The two VA options of a free push exclude each other (checked before the demos are read with them)."""
    if push_hands and hide_pushed:
        raise ValueError("push_hands and hide_pushed (bc_checkpoint's config, TCAConfig) cannot both be set: the "
                         "pushing hand is steered relative to the pushed body, which hide_pushed hides")
