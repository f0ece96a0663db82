"""Policy and value networks, and the running observation normaliser.

Every policy (expert, student, fine-tuned) has the one interface ``act(obs) -> (mean, std)`` on
raw (unnormalised) observations; the normaliser lives inside the policy, so a checkpoint's actor
is self-contained.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from polymimic.configs import Config, param

ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh, "silu": nn.SiLU}


@dataclass
class PolicyConfig(Config):
    actor_hidden: tuple[int, ...] = param((1024, 512), "actor MLP hidden sizes", ge=1, le=1 << 16)
    critic_hidden: tuple[int, ...] = param((1024, 512), "critic MLP hidden sizes", ge=1, le=1 << 16)
    activation: str = param("relu", "hidden activation", choices=tuple(ACTIVATIONS))
    action_std: float = param(0.055, "fixed Gaussian std of the actions (PM2 logstd -2.9)", gt=0)
    init_output_scale: float = param(0.01, "scale of the output layer's initial weights", gt=0)


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int, activation: str = "relu") -> nn.Module:
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation '{activation}' (choose from {sorted(ACTIVATIONS)})")
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), ACTIVATIONS[activation]()]
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


@torch.no_grad()
def batch_moments(x: torch.Tensor) -> torch.Tensor:
    """[count, sum, sum of squares] of a batch (..., D) in float64, summed over data-parallel
    ranks: what :meth:`ObsNormalizer.merge` folds in (one pass for several normalisers)."""
    x = x.reshape(-1, x.shape[-1]).double()
    moments = torch.cat([x.new_tensor([x.shape[0]]), x.sum(0), (x * x).sum(0)])
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.all_reduce(moments)
    return moments


def update_normalizers(normalizers, x: torch.Tensor) -> None:
    """:meth:`ObsNormalizer.update` of each of ``normalizers`` with the same batch ``x``, its
    moments computed once."""
    live = [m for m in normalizers if not m.frozen]
    if live:
        moments = batch_moments(x)
        for m in live:
            m.merge(moments)


class ObsNormalizer(nn.Module):
    """Running mean/variance (parallel Welford), clamped output; frozen with ``.frozen = True``."""

    def __init__(self, dim: int, clip: float = 5.0, eps: float = 1e-5):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.tensor(0.0, dtype=torch.float64))
        self.clip = clip
        self.eps = eps
        self.frozen = False

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        if not self.frozen:
            self.merge(batch_moments(x))

    @torch.no_grad()
    def merge(self, moments: torch.Tensor) -> None:
        """Fold in a batch's :func:`batch_moments` (parallel Welford); frozen: nothing."""
        n = moments[0].item()
        if self.frozen or n == 0:
            return
        d = self.mean.shape[0]
        b_mean = moments[1 : 1 + d] / n
        b_var = (moments[1 + d :] / n - b_mean**2).clamp_min(0.0)
        total = self.count + n
        delta = b_mean - self.mean.double()
        new_mean = self.mean.double() + delta * (n / total)
        m2 = self.var.double() * self.count + b_var * n + delta**2 * self.count * n / total
        self.mean.copy_(new_mean.float())
        self.var.copy_((m2 / total).float())
        self.count.copy_(total)

    def same_map(self, other: ObsNormalizer) -> bool:
        """Whether ``other`` normalises every input exactly as this one does."""
        return (
            self.clip == other.clip
            and self.eps == other.eps
            and torch.equal(self.mean, other.mean)
            and torch.equal(self.var, other.var)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = (x - self.mean).div_(torch.sqrt(self.var + self.eps))  # in place: one allocation
        return y.clamp_(-self.clip, self.clip)


class Actor(nn.Module):
    """Gaussian policy with a fixed (not learned) standard deviation."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: tuple[int, ...] = (1024, 512),
        activation: str = "relu",
        action_std: float = 0.05,
        init_output_scale: float = 0.01,
    ):
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.normalizer = ObsNormalizer(obs_dim)
        self.net = mlp(obs_dim, hidden, act_dim, activation)
        last = self.net[-1]
        with torch.no_grad():  # small initial actions: start near the PD/reference default
            last.weight.mul_(init_output_scale)
            last.bias.zero_()
        self.register_buffer("log_std", torch.full((act_dim,), math.log(action_std)))

    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.act_normalized(self.normalizer(obs))

    def act_normalized(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`act` on observations already passed through ``self.normalizer``."""
        mean = self.net(x)
        return mean, self.log_std.exp().expand_as(mean)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.act(obs)[0]

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mean, std = self.act(obs)
        return gaussian_log_prob(mean, std, actions)


def gaussian_log_prob(mean: torch.Tensor, std: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Sum over action dims of the diagonal Gaussian log density."""
    var = std * std
    return (-((x - mean) ** 2) / (2 * var) - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)


class Critic(nn.Module):
    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = (1024, 512), activation="relu"):
        super().__init__()
        self.normalizer = ObsNormalizer(obs_dim)
        self.net = mlp(obs_dim, hidden, 1, activation)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value_normalized(self.normalizer(obs))

    def value_normalized(self, x: torch.Tensor) -> torch.Tensor:
        """The value of observations already passed through ``self.normalizer``."""
        return self.net(x).squeeze(-1)
