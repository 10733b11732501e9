"""The Temporal-Context Action policy (paper Fig. 3, eqs. 3): LH context encoder, primitive context encoder,
action decoder, as a PyTorch module.

- LH context encoder: the last W VA frames, embedded by a linear layer, plus absolute (sinusoidal) positional
  encoding, through multi-head self-attention (eq. 3, scaled dot-product): Q_LH. A critic head on its last
  token gives V(delta_t, t) (the VA frame carries the time t).
- Primitive context encoder: self-attention over the LH_plan tokens (each step's text embedding, arm, PA, and
  its R_LLM(o_t) progress, with the current R_LLM(o_t)) and over the LH_demo keyframe tokens (a reference
  demo's VA and R_LLM(s_t)); a cross-attention of plan tokens over demo tokens fuses them into K_PA = V_PA.
- Action decoder: cross-attention of Q_LH over K_PA, V_PA, then a head giving the mean of a Gaussian over the
  action space; the log std is a learned state-independent vector.

The plan and the demo context are fixed for one LH task, so they are buffers of the module (saved with the
weights); what changes per step (the VA window, the plan progress, R_LLM(o_t)) is the forward's input.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from maptca.policy.config import TCAConfig

VA_STD_FLOOR = 1e-2   # features that barely vary in the demos (e.g. a fixed quaternion part) are not blown up
ACTION_STD_FLOOR = 1e-3


def sinusoidal_encoding(length: int, d_model: int) -> torch.Tensor:
    """(length, d_model) absolute positional encoding of Vaswani et al. (the paper's [24])."""
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
    pe = torch.zeros(length, d_model)
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div)[:, : d_model // 2]
    return pe


def _self_attention(c: TCAConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(c.d_model, c.n_heads, c.ff_dim, c.dropout, batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class CrossAttentionBlock(nn.Module):
    """Pre-norm cross-attention (queries over a context) with a feed-forward, both residual."""

    def __init__(self, c: TCAConfig):
        super().__init__()
        self.norm_q, self.norm_kv, self.norm_ff = (nn.LayerNorm(c.d_model) for _ in range(3))
        self.attn = nn.MultiheadAttention(c.d_model, c.n_heads, dropout=c.dropout, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(c.d_model, c.ff_dim), nn.GELU(), nn.Linear(c.ff_dim, c.d_model))

    def forward(self, q: torch.Tensor, kv: torch.Tensor, kv_pad: torch.Tensor | None = None) -> torch.Tensor:
        kvn = self.norm_kv(kv)
        x = q + self.attn(self.norm_q(q), kvn, kvn, key_padding_mask=kv_pad, need_weights=False)[0]
        return x + self.ff(self.norm_ff(x))


class LHContextEncoder(nn.Module):
    def __init__(self, c: TCAConfig):
        super().__init__()
        self.embed = nn.Linear(c.va_dim, c.d_model)
        self.register_buffer("pe", sinusoidal_encoding(c.window, c.d_model), persistent=False)
        self.attn = _self_attention(c, c.lh_layers)
        self.norm = nn.LayerNorm(c.d_model)
        self.critic = nn.Sequential(nn.Linear(c.d_model, c.ff_dim), nn.Tanh(), nn.Linear(c.ff_dim, 1))

    def forward(self, va: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """va (B, W, F) normalised -> Q_LH (B, W, d), V (B,)."""
        q = self.norm(self.attn(self.embed(va) + self.pe))
        return q, self.critic(q[:, -1]).squeeze(-1)


class PrimitiveContextEncoder(nn.Module):
    """The demo branch depends only on the LH task, so it runs once per call and is shared by the batch; the
    current R_LLM(o_t) enters with the plan tokens, whose cross-attention over the demo keyframes (which carry
    R_LLM(s_t)) relates the two."""

    def __init__(self, c: TCAConfig):
        super().__init__()
        self.plan_static_embed = nn.Linear(c.plan_token_dim, c.d_model)
        self.plan_dynamic_embed = nn.Linear(c.progress_dim + 1, c.d_model, bias=False)
        self.demo_embed = nn.Linear(c.demo_token_dim + 1, c.d_model)
        self.register_buffer("plan_pe", sinusoidal_encoding(c.max_plan_steps, c.d_model), persistent=False)
        self.register_buffer("demo_pe", sinusoidal_encoding(c.demo_tokens, c.d_model), persistent=False)
        self.plan_attn = _self_attention(c, c.pa_layers)
        self.demo_attn = _self_attention(c, c.pa_layers)
        self.fuse = CrossAttentionBlock(c)
        self.norm = nn.LayerNorm(c.d_model)

    def forward(self, plan_static: torch.Tensor, plan_pad: torch.Tensor, progress: torch.Tensor,
                demo_static: torch.Tensor, demo_reward: torch.Tensor, r_now: torch.Tensor) -> torch.Tensor:
        """plan_static (S, P), plan_pad (S,) True = padding, progress (B, S, 3), demo_static (K, D),
        demo_reward (K,) R_LLM(s_t), r_now (B,) R_LLM(o_t) -> K_PA = V_PA (B, S, d)."""
        B, S = progress.shape[:2]
        dynamic = torch.cat([progress, r_now[:, None, None].expand(B, S, 1)], dim=-1)        # (B, S, 4)
        plan = self.plan_static_embed(plan_static) + self.plan_pe[:S] + self.plan_dynamic_embed(dynamic)   # (B, S, d)
        hp = self.plan_attn(plan, src_key_padding_mask=plan_pad.expand(B, -1))               # (B, S, d)
        demo = self.demo_embed(torch.cat([demo_static, demo_reward[:, None]], dim=-1)) + self.demo_pe   # (K, d)
        hd = self.demo_attn(demo[None])                                                       # (1, K, d)
        # every query attends over the same demo tokens: as one batch of B*S queries, the demo's keys and
        # values are projected once rather than once per sample (the same numbers)
        return self.norm(self.fuse(hp.reshape(1, B * S, -1), hd).reshape(B, S, -1))


class TCAPolicy(nn.Module):
    """pi(a | o_t) and V(o_t) of the TCA policy for one LH task.

    Args:
        config: the sizes.
        va_mean, va_std: (F,) normalisation of VA frames (from the demos).
        action_mean, action_std: (A,) normalisation of actions: the Gaussian is over normalised actions z and
            the env receives ``z * action_std + action_mean`` (`env_action`). Positions vary by centimetres while
            the closure spans [0, 1]; unnormalised, BC would fit the closure only.
        va_noise_mask: (F,) 1 where BC's input noise applies (physical features), 0 elsewhere (time, clocks).
        plan_static: (S', P) LH_plan tokens, S' <= max_plan_steps (padded here).
        demo_static: (K, D) LH_demo keyframe tokens; demo_reward: (K,) R_LLM(s_t) at those keyframes.
    """

    def __init__(self, config: TCAConfig, va_mean: torch.Tensor | None = None, va_std: torch.Tensor | None = None,
                 plan_static: torch.Tensor | None = None, demo_static: torch.Tensor | None = None,
                 demo_reward: torch.Tensor | None = None, action_mean: torch.Tensor | None = None,
                 action_std: torch.Tensor | None = None, va_noise_mask: torch.Tensor | None = None):
        super().__init__()
        c = self.config = config
        am = torch.zeros(c.action_dim) if action_mean is None else torch.as_tensor(action_mean).float()
        ast = torch.ones(c.action_dim) if action_std is None else torch.as_tensor(action_std).float()
        if am.shape != (c.action_dim,) or ast.shape != (c.action_dim,):
            raise ValueError(f"action_mean and action_std must have shape ({c.action_dim},); got {tuple(am.shape)} "
                             f"and {tuple(ast.shape)}")
        self.register_buffer("action_mean", am)
        self.register_buffer("action_std", ast.clamp_min(ACTION_STD_FLOOR))
        self.register_buffer("va_mean", torch.zeros(c.va_dim) if va_mean is None else torch.as_tensor(va_mean).float())
        std = torch.ones(c.va_dim) if va_std is None else torch.as_tensor(va_std).float()
        self.register_buffer("va_std", std.clamp_min(VA_STD_FLOOR))
        mask = torch.ones(c.va_dim) if va_noise_mask is None else torch.as_tensor(va_noise_mask).float()
        self.register_buffer("va_noise_mask", mask)   # which VA features BC's input noise perturbs
        read = torch.ones(c.va_dim, dtype=torch.bool)
        read[list(c.va_ignored)] = False
        self.register_buffer("va_read", read, persistent=False)   # from the config: not in older state dicts
        if self.va_mean.shape != (c.va_dim,) or self.va_std.shape != (c.va_dim,):
            raise ValueError(f"va_mean and va_std must have shape ({c.va_dim},); got {tuple(self.va_mean.shape)} and "
                             f"{tuple(self.va_std.shape)}")
        self.lh = LHContextEncoder(c)
        self.log_std = nn.Parameter(torch.full((c.action_dim,), float(c.init_log_std)))
        if c.use_context:
            S, K = c.max_plan_steps, c.demo_tokens
            plan = torch.zeros(S, c.plan_token_dim)
            pad = torch.ones(S, dtype=torch.bool)
            if plan_static is not None:
                ps = torch.as_tensor(plan_static).float()
                if ps.ndim != 2 or ps.shape[0] > S or ps.shape[1] != c.plan_token_dim:
                    raise ValueError(f"plan_static must have shape (<= {S}, {c.plan_token_dim}); got {tuple(ps.shape)}")
                plan[: ps.shape[0]], pad[: ps.shape[0]] = ps, False
            else:
                pad[0] = False
            self.register_buffer("plan_static", plan)
            self.register_buffer("plan_pad", pad)
            ds = torch.zeros(K, c.demo_token_dim) if demo_static is None else torch.as_tensor(demo_static).float()
            dr = torch.zeros(K) if demo_reward is None else torch.as_tensor(demo_reward).float()
            if ds.shape != (K, c.demo_token_dim) or dr.shape != (K,):
                raise ValueError(f"demo_static must have shape ({K}, {c.demo_token_dim}) and demo_reward ({K},); got "
                                 f"{tuple(ds.shape)} and {tuple(dr.shape)}")
            self.register_buffer("demo_static", ds)
            self.register_buffer("demo_reward", dr)
            self.pa = PrimitiveContextEncoder(c)
            self.decoder = CrossAttentionBlock(c)
        else:
            self.decoder = nn.Sequential(nn.LayerNorm(c.d_model), nn.Linear(c.d_model, c.ff_dim), nn.GELU(),
                                         nn.Linear(c.ff_dim, c.d_model))
        self.head = nn.Sequential(nn.LayerNorm(c.d_model), nn.Linear(c.d_model, c.action_dim))

    @property
    def plan_steps(self) -> int:
        return int((~self.plan_pad).sum()) if self.config.use_context else 0

    def forward(self, va: torch.Tensor, progress: torch.Tensor | None = None, r_now: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """va (B, W, F) raw VA frames, progress (B, S, 3) with S = max_plan_steps (zero rows past the plan),
        r_now (B,) -> mean of the normalised action (B, A), value (B,)."""
        c = self.config
        if va.ndim != 3 or va.shape[1:] != (c.window, c.va_dim):
            raise ValueError(f"va must have shape (B, {c.window}, {c.va_dim}); got {tuple(va.shape)}")
        x = (va - self.va_mean) / self.va_std
        if c.hide_pushed:   # a hidden pose (NaN, `VAFeatures`) reads as the visible frames' mean
            x = torch.nan_to_num(x, nan=0.0)
        if c.va_ignored:   # read as the demos' mean
            x = torch.where(self.va_read, x, torch.zeros((), dtype=x.dtype, device=x.device))
        q_lh, value = self.lh(x)
        if c.use_context:
            B = va.shape[0]
            if progress is None or progress.shape != (B, c.max_plan_steps, c.progress_dim):
                raise ValueError(f"progress must have shape ({B}, {c.max_plan_steps}, {c.progress_dim}); got "
                                 f"{None if progress is None else tuple(progress.shape)}")
            if r_now is None or r_now.shape != (B,):
                raise ValueError(f"r_now must have shape ({B},); got {None if r_now is None else tuple(r_now.shape)}")
            # The padding is a suffix and masked wherever it is a key, so the plan's real tokens are computed
            # exactly without it; and only the last VA frame's query is decoded (the head reads no other).
            n = self.plan_steps
            kv = self.pa(self.plan_static[:n], self.plan_pad[:n], progress[:, :n], self.demo_static,
                         self.demo_reward, r_now)
            x = self.decoder(q_lh[:, -1:], kv, self.plan_pad[:n].expand(B, -1))
        else:
            x = q_lh[:, -1:] + self.decoder(q_lh[:, -1:])
        return self.head(x[:, -1]), value

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.action_mean) / self.action_std

    def env_action(self, z: torch.Tensor) -> torch.Tensor:
        """Normalised action z (B, A) -> the env's task-space command (B, A)."""
        return z * self.action_std + self.action_mean

    def distribution(self, mean: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))
