"""The DA-PPO loss terms (paper eqs. 4 and 5) and GAE, as small pure functions.

- Eq. (4), the encoder's value loss: L_E = 1/T sum_i sum_t [R_LLM + gamma V(delta_{t+1}) - V(delta_t)]^2, the
  squared TD error with the bootstrapped target held fixed (semi-gradient), summed over the N envs and averaged
  over the T steps. A shuffled minibatch is passed as T = M rows of N = 1, i.e. the mean over its samples.
- Eq. (5), the decoder's loss: L_D = L_clip + lambda * sum_{(s, a_hat) in rho_D} [pi(a|s) - pi_LH(a_hat|s)]^2,
  read (as in DA-PPO [15]) as the clipped PPO loss plus lambda times the squared distance between the policy's
  action (its Gaussian mean) and the demonstrated action, summed over action dims and averaged over the demo
  minibatch. The printed "- 1/T" before lambda is taken as the 1/T normalisation of the sum.
"""

from __future__ import annotations

import torch


def encoder_value_loss(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor,
                       gamma: float) -> torch.Tensor:
    """Eq. (4) on (T, N) tensors; `next_values` already 0 where an episode terminated (and bootstrapped where
    it was truncated); it is the fixed target, so no gradient flows through it."""
    td = rewards + gamma * next_values.detach() - values
    return td.pow(2).sum() / rewards.shape[0]


def demo_loss(policy_actions: torch.Tensor, demo_actions: torch.Tensor, lam: float) -> torch.Tensor:
    """The demonstration term of eq. (5): lam * mean over demo pairs of sum_a (mu(s) - a_hat)^2; (B, A) inputs."""
    return lam * (policy_actions - demo_actions).pow(2).sum(dim=-1).mean()


def clipped_policy_loss(logp_new: torch.Tensor, logp_old: torch.Tensor, advantages: torch.Tensor,
                        clip: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PPO's clipped surrogate L(theta, phi) (to minimise), the approximate KL and the clip fraction."""
    log_ratio = logp_new - logp_old
    ratio = log_ratio.exp()
    loss = torch.max(-advantages * ratio, -advantages * ratio.clamp(1 - clip, 1 + clip)).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clipfrac = ((ratio - 1).abs() > clip).float().mean()
    return loss, approx_kl, clipfrac


def gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, ended: torch.Tensor,
        gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation on (T, N) tensors. `next_values` is V(s_{t+1}) (0 after termination,
    the final observation's value after truncation); `ended` cuts the trace at episode ends. Returns
    (advantages, returns)."""
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(T)):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * lam * (1.0 - ended[t].float()) * last
        adv[t] = last
    return adv, adv + values
