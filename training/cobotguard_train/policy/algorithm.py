"""P3O, the penalized PPO of Zhang et al. 2022 ("Penalized Proximal Policy Optimization for Safe Reinforcement
Learning"), used by the paper (Section III-C-1) for the constrained MDP of Table I.

Pure functions over tensors, so that each piece can be checked against hand-computed values
(``tests/test_train_policy.py``):
- :func:`gae`: generalized advantage estimation, for the reward and, with the same lambda, for each cost;
- :func:`p3o_loss`: the clipped reward surrogate plus, per cost i,
  ``kappa * max(0, clipped cost surrogate_i + (1 - gamma) (J_Ci - eps_i))`` (the exact ReLU penalty of
  P3O; the cost surrogate is the pessimistic one, the max of the unclipped and clipped ratio terms).
Shapes: T steps, E envs, K costs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


def gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, last_values: torch.Tensor,
        gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns (both shaped like ``rewards``).

    rewards (T, E[, K]) of the transitions; values (T, E[, K]) V(s_t); dones (T, E) bool: the episode ended at
    transition t (no bootstrap across it; time-outs are bootstrapped by the caller, in the reward);
    last_values (E[, K]) V(s_T) after the window. delta_t = r_t + gamma V(s_{t+1}) (1 - d_t) - V(s_t);
    A_t = delta_t + gamma lam (1 - d_t) A_{t+1}; returns = A + V."""
    T = rewards.shape[0]
    nonterm = (~dones).to(rewards.dtype)
    if rewards.dim() == 3:
        nonterm = nonterm.unsqueeze(-1)
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in range(T - 1, -1, -1):
        next_v = last_values if t == T - 1 else values[t + 1]
        delta = rewards[t] + gamma * next_v * nonterm[t] - values[t]
        last = delta + gamma * lam * nonterm[t] * last
        adv[t] = last
    return adv, adv + values


@dataclass(frozen=True)
class P3OTerms:
    loss: torch.Tensor  # total, to minimize
    surrogate: torch.Tensor  # the reward part (the clipped surrogate, negated)
    penalty: torch.Tensor  # kappa * sum_i relu(...)
    cost_surrogates: torch.Tensor  # (K,) clipped cost surrogates
    violations: torch.Tensor  # (K,) (1 - gamma) (J_Ci - eps_i)


def p3o_loss(log_prob: torch.Tensor, old_log_prob: torch.Tensor, adv: torch.Tensor, cost_adv: torch.Tensor,
             cost_returns_mean: torch.Tensor, cost_limits: torch.Tensor, kappa: float, gamma: float,
             clip: float, penalize: bool = True, batch_mean=None) -> P3OTerms:
    """The P3O policy loss on a batch of N samples.

    log_prob, old_log_prob, adv (N,); cost_adv (N, K); cost_returns_mean (K,): J_Ci, the batch's mean
    discounted cost-to-go; cost_limits (K,): eps_i (same units as J_C). ``penalize=False`` (the constraint
    delay of the first iterations) drops the penalty. ``batch_mean``: when the batch is split over processes,
    the mean over all of them of a (K,) tensor (``distributed.Dist.mean``): the penalty's ReLU acts on the whole
    batch's cost surrogate, not each part's (the mean of the parts' gradients is then the whole batch's)."""
    ratio = torch.exp(log_prob - old_log_prob)
    clipped = ratio.clamp(1.0 - clip, 1.0 + clip)
    surrogate = -torch.min(ratio * adv, clipped * adv).mean()
    r, rc = ratio.unsqueeze(-1), clipped.unsqueeze(-1)
    cost_surr = torch.max(r * cost_adv, rc * cost_adv).mean(0)  # (K,)
    violations = (1.0 - gamma) * (cost_returns_mean - cost_limits)
    if batch_mean is None:
        penalty = kappa * torch.relu(cost_surr + violations).sum() if penalize else surrogate.new_zeros(())
    else:  # relu(x) = x where the whole batch's x > 0: that part's gradient, summed over the parts, is exact
        active = (batch_mean(cost_surr.detach()) + violations > 0).to(cost_surr.dtype)
        penalty = kappa * (active * (cost_surr + violations)).sum() if penalize else surrogate.new_zeros(())
    return P3OTerms(surrogate + penalty, surrogate, penalty, cost_surr.detach(), violations.detach())


def adapt_lr(lr: float, kl: float, desired_kl: float, lo: float = 1e-5, hi: float = 1e-2) -> float:
    """rsl_rl's adaptive schedule: shrink the step when the policy moved too far (KL > 2 x desired), grow it
    when it barely moved (KL < desired / 2)."""
    if kl > 2.0 * desired_kl:
        lr = lr / 1.5
    elif 0.0 < kl < desired_kl / 2.0:
        lr = lr * 1.5
    return min(max(lr, lo), hi)


def gaussian_kl(mu_old: torch.Tensor, std_old: torch.Tensor, mu: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Mean KL(old || new) of diagonal Gaussians (N, D)."""
    return (torch.log(std / std_old) + (std_old**2 + (mu_old - mu) ** 2) / (2.0 * std**2) - 0.5).sum(-1).mean()
