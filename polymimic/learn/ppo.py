"""PPO for the batched tracking environment: rollout storage, GAE, the clipped update.

Our own (about 200 lines) rather than rsl-rl-lib's: rsl-rl 5.5 hard-codes NCCL and cuda devices
in its multi-process path (so data-parallel training on CPU with gloo is impossible through it),
its Distillation has neither a BC/DAgger mix ratio nor an NLL loss, and we want bf16 autocast for
the CPU update. The update rules follow the anchors (anchors_method.md section 8).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from polymimic.configs import Config, param
from polymimic.learn import distributed
from polymimic.policy.checkpoint import finite
from polymimic.policy.networks import Actor, Critic, ObsNormalizer


@dataclass
class PPOConfig(Config):
    """The defaults are the anchors' (ProtoMotions 2) values, the paper's setting."""

    horizon: int = param(32, "control steps per env per iteration", ge=1, le=100_000)
    gamma: float = param(0.99, "discount", ge=0, le=1)
    lam: float = param(0.95, "GAE lambda", ge=0, le=1)
    clip: float = param(0.2, "ratio clip", gt=0)
    epochs: int = param(1, "passes over the rollout per iteration", ge=1, le=1000)
    minibatches: int = param(8, "minibatches per epoch", ge=1, le=1 << 16)
    actor_lr: float = param(2e-5, "actor learning rate", gt=0)
    critic_lr: float = param(1e-4, "critic learning rate", gt=0)
    max_grad_norm: float = param(50.0, "gradient-norm clip", gt=0)
    value_coef: float = param(1.0, "value-loss weight", ge=0)
    bounds_coef: float = param(10.0, "quadratic penalty on |mean| > 1 (absolute mode)", ge=0)
    desired_kl: float | None = param(None, "adaptive actor lr (rsl-rl style) when set", gt=0)
    normalize_values: bool = param(True, "value targets normalised by running statistics")
    # a CPU with bf16 dot products (AVX512-BF16, AMX) runs the update 2-3x faster in bf16, one
    # without them 5x slower (emulated); walk from scratch needed 7-31 % more samples in bf16
    # (results/bf16_update_ab.md), so it is not the default
    bf16: bool | None = param(
        False, "bf16 autocast for the update; none: where the CPU computes bf16 natively"
    )
    # a fine-tune from a distilled student starts with a random critic whose advantages would
    # otherwise undo the student
    critic_warmup_iterations: int = param(0, "updates in which only the critic learns", ge=0)
    # stage 3: PPO's own steps drift a distilled student off what it learned (Table 1's fine-tunes
    # lost 0.17-0.33 success within a few dozen updates); a KL penalty to the policy it started
    # from (KL-regularised RL) keeps what the student knew unless the advantages pay for it
    anchor_kl_coef: float = param(
        0.0, "weight of KL(initial actor || actor) on the rollout's states", ge=0
    )


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` is a CPU with bf16 dot-product instructions (AVX512-BF16 or AMX), where
    the bf16 update is the faster one; ``ppo.bf16=none`` picks bf16 there and fp32 elsewhere."""
    if device.type != "cpu":
        return False
    caps = torch.cpu.get_capabilities()
    return bool(caps.get("avx512_bf16") or caps.get("amx_bf16"))


def use_bf16(setting: bool | None, device: torch.device) -> bool:
    """A ``bf16`` setting (ppo.bf16, distill.bf16) resolved: None means :func:`native_bf16`."""
    return native_bf16(device) if setting is None else setting


def all_finite(tensors) -> bool:
    """Whether every tensor holds only finite numbers on every rank: the same answer on each
    rank (one all-reduce), so that all stop together."""
    flags = torch.stack([finite(t) for t in tensors]).all().float()
    return bool(distributed.all_reduce_mean(flags) == 1.0)


def check_finite(what: str, tensors) -> None:
    """FloatingPointError (a diverged learner: the trainer stops the run) unless all_finite."""
    if not all_finite(tensors):
        raise FloatingPointError(f"{what} hold NaN or inf")


def gaussian_kl(mean_p, std_p, mean_q, std_q) -> torch.Tensor:
    """KL(p || q) of diagonal Gaussians, summed over the last dimension."""
    var_ratio = (std_p / std_q) ** 2
    return 0.5 * (var_ratio + ((mean_p - mean_q) / std_q) ** 2 - 1.0 - torch.log(var_ratio)).sum(-1)


def compute_gae(
    rewards: torch.Tensor,  # [T, N]
    values: torch.Tensor,  # [T, N] V(s_t)
    next_values: torch.Tensor,  # [T, N] V(s_{t+1}) of the *pre-reset* next state
    terminated: torch.Tensor,  # [T, N] bool: true failure, no bootstrap
    done: torch.Tensor,  # [T, N] bool: episode ended (terminated or truncated)
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation with bootstrapping through truncations.

    A truncated step bootstraps from V(s_{t+1}) of its own final state; a terminated step does
    not; neither lets the advantage recursion cross into the next episode.
    """
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    not_term = (~terminated).to(rewards.dtype)
    not_done = (~done).to(rewards.dtype)
    for t in reversed(range(T)):
        delta = rewards[t] + gamma * next_values[t] * not_term[t] - values[t]
        last = delta + gamma * lam * not_done[t] * last
        adv[t] = last
    return adv, adv + values


class RolloutBuffer:
    def __init__(
        self,
        horizon: int,
        num_envs: int,
        obs_dim: int,
        act_dim: int,
        device: str | torch.device | None = None,
    ):
        z = lambda *s: torch.zeros(horizon, num_envs, *s, device=device)  # noqa: E731
        self.obs = z(obs_dim)
        self.actions = z(act_dim)
        self.log_probs = z()
        self.rewards = z()
        self.values = z()
        self.next_values = z()
        self.terminated = torch.zeros(horizon, num_envs, dtype=torch.bool, device=device)
        self.done = torch.zeros(horizon, num_envs, dtype=torch.bool, device=device)
        # the KL anchor's weight on each sample (1 everywhere unless the trainer says otherwise)
        self.anchor_weight = torch.ones(horizon, num_envs, device=device)
        self.step = 0

    def add(
        self, obs, actions, log_probs, rewards, values, next_values, terminated, done,
        anchor_weight=None,
    ):  # fmt: skip
        t = self.step
        if anchor_weight is not None:
            self.anchor_weight[t] = anchor_weight
        self.obs[t] = obs
        self.actions[t] = actions
        self.log_probs[t] = log_probs
        self.rewards[t] = rewards
        self.values[t] = values
        self.next_values[t] = next_values
        self.terminated[t] = terminated
        self.done[t] = done
        self.step += 1


class PPO:
    def __init__(self, actor: Actor, critic: Critic, cfg: PPOConfig):
        self.actor, self.critic, self.cfg = actor, critic, cfg
        # the learner's device: the actor's (cpu, or the simulator's cuda:K)
        self.device = next(actor.parameters()).device
        self.bf16 = use_bf16(cfg.bf16, self.device)
        # fused: one kernel per step for all tensors, 5x cheaper on the CPU than the default
        # per-tensor loop (the same Adam; last-bit rounding differs)
        fused = self.device.type in ("cpu", "cuda")
        self.actor_opt = torch.optim.Adam(actor.net.parameters(), lr=cfg.actor_lr, fused=fused)
        self.critic_opt = torch.optim.Adam(critic.net.parameters(), lr=cfg.critic_lr, fused=fused)
        # running stats of the value targets
        self.value_norm = ObsNormalizer(1, clip=1e9).to(self.device)
        self.params = [*actor.net.parameters(), *critic.net.parameters()]
        self.num_updates = 0
        self.anchor: Actor | None = None
        if cfg.anchor_kl_coef > 0:
            self.set_anchor(actor)

    def set_anchor(self, actor: Actor) -> None:
        """The policy the KL penalty pulls towards: a frozen copy of ``actor`` as it is now."""
        self.anchor = copy.deepcopy(actor).eval().requires_grad_(False)

    # critic in "return units"
    def value(self, obs: torch.Tensor) -> torch.Tensor:
        v = self.critic(obs)
        if self.cfg.normalize_values:
            v = v * torch.sqrt(self.value_norm.var + 1e-5) + self.value_norm.mean
        return v

    def update(self, buf: RolloutBuffer) -> dict[str, float]:
        cfg = self.cfg
        adv, returns = compute_gae(
            buf.rewards, buf.values, buf.next_values, buf.terminated, buf.done, cfg.gamma, cfg.lam
        )
        obs = buf.obs.flatten(0, 1)
        actions = buf.actions.flatten(0, 1)
        old_logp = buf.log_probs.flatten(0, 1)
        adv = adv.flatten()
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        returns = returns.flatten()
        if cfg.normalize_values:
            self.value_norm.update(returns[:, None])
            targets = (returns - self.value_norm.mean) / torch.sqrt(self.value_norm.var + 1e-5)
        else:
            targets = returns
        train_actor = self.num_updates >= cfg.critic_warmup_iterations
        self.num_updates += 1
        actor_in, critic_in = self._normalized_inputs(obs)
        n = obs.shape[0]
        mb = max(n // cfg.minibatches, 1)
        stats = {"actor_loss": 0.0, "value_loss": 0.0, "kl": 0.0, "clip_frac": 0.0}
        if self.anchor is not None:
            stats["anchor_kl"] = 0.0
            anchor_weight = buf.anchor_weight.flatten()
            with torch.no_grad():  # frozen: its actions on the rollout once per update
                anchor_mean, anchor_std = self.anchor.act(obs)
        count = 0
        for _ in range(cfg.epochs):
            # cpu: the global generator as always; cuda: the device's generator, no transfer
            perm = (
                torch.randperm(n)
                if self.device.type == "cpu"
                else torch.randperm(n, device=self.device)
            )
            for i in range(0, n - mb + 1, mb):
                idx = perm[i : i + mb]
                x_actor = actor_in.index_select(0, idx)
                x_critic = x_actor if critic_in is None else critic_in.index_select(0, idx)
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
                    mean, std = self.actor.act_normalized(x_actor)
                    v = self.critic.value_normalized(x_critic)
                mean, v = mean.float(), v.float()
                std = std.float()
                var = std * std
                logp = (-((actions[idx] - mean) ** 2) / (2 * var) - torch.log(std)).sum(-1)
                logp = logp - 0.5 * actions.shape[-1] * 1.8378770664093453  # log(2 pi)
                ratio = torch.exp(logp - old_logp[idx])
                a = adv[idx]
                surr = torch.min(ratio * a, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a)
                actor_loss = -surr.mean()
                if self.anchor is not None:
                    kl_each = gaussian_kl(anchor_mean[idx], anchor_std[idx], mean, std)
                    anchor_kl = (anchor_weight[idx] * kl_each).mean()
                    actor_loss = actor_loss + cfg.anchor_kl_coef * anchor_kl
                    stats["anchor_kl"] += anchor_kl.item()
                if cfg.bounds_coef > 0:
                    excess = (mean.abs() - 1.0).clamp_min(0)
                    actor_loss = actor_loss + cfg.bounds_coef * (excess**2).sum(-1).mean()
                value_loss = (v - targets[idx]).pow(2).mean()
                self.actor_opt.zero_grad(set_to_none=True)
                self.critic_opt.zero_grad(set_to_none=True)
                loss = cfg.value_coef * value_loss
                if train_actor:  # during the critic warm-up the actor needs no gradients
                    loss = loss + actor_loss
                loss.backward()
                distributed.average_gradients(self.params)
                actor_norm = torch.nn.utils.clip_grad_norm_(
                    self.actor.net.parameters(), cfg.max_grad_norm
                )
                critic_norm = torch.nn.utils.clip_grad_norm_(
                    self.critic.net.parameters(), cfg.max_grad_norm
                )
                # before the step: no non-finite gradient reaches the weights
                check_finite("PPO loss or gradients", [loss, actor_norm, critic_norm])
                if train_actor:
                    self.actor_opt.step()
                self.critic_opt.step()
                with torch.no_grad():
                    log_ratio = logp - old_logp[idx]
                    kl = distributed.all_reduce_mean(((ratio - 1) - log_ratio).mean()).item()
                    stats["kl"] += kl
                    stats["clip_frac"] += ((ratio - 1).abs() > cfg.clip).float().mean().item()
                stats["actor_loss"] += actor_loss.item()
                stats["value_loss"] += value_loss.item()
                count += 1
                if cfg.desired_kl is not None and train_actor:
                    self._adapt_lr(kl)
        self._check_weights(obs[idx])
        out = {k: v / max(count, 1) for k, v in stats.items()}
        out["actor_lr"] = self.actor_opt.param_groups[0]["lr"] if train_actor else 0.0
        return out

    @torch.no_grad()
    def _normalized_inputs(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The actor's and the critic's normalised observations, computed once per update (the
        statistics stay fixed during it); the critic's is None when its normaliser maps inputs
        exactly as the actor's does (the usual case: both see the same rollouts). With bf16 they
        are stored in bf16, the cast autocast would otherwise repeat at every minibatch."""
        dtype = torch.bfloat16 if self.bf16 else obs.dtype
        actor_in = self.actor.normalizer(obs).to(dtype)
        if self.critic.normalizer.same_map(self.actor.normalizer):
            return actor_in, None
        return actor_in, self.critic.normalizer(obs).to(dtype)

    @torch.no_grad()
    def _check_weights(self, obs: torch.Tensor) -> None:
        """Weights and statistics finite, and so are their outputs on a minibatch (finite but
        huge weights overflow): else the update diverged."""
        tensors = [*self.actor.state_dict().values(), *self.critic.state_dict().values()]
        tensors += [*self.value_norm.state_dict().values()]
        check_finite("PPO weights or normalisers", tensors)
        check_finite("PPO actions or values", [self.actor.act(obs)[0], self.value(obs)])

    def _adapt_lr(self, kl: float) -> None:
        lr = self.actor_opt.param_groups[0]["lr"]
        if kl > 2.0 * self.cfg.desired_kl:
            lr = max(lr / 1.5, 1e-6)
        elif kl < 0.5 * self.cfg.desired_kl:
            lr = min(lr * 1.5, 1e-2)
        for g in self.actor_opt.param_groups:
            g["lr"] = lr

    def state_dict(self) -> dict:
        return {
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "value_norm": self.value_norm.state_dict(),
            "num_updates": torch.tensor(self.num_updates),
            **({"anchor": self.anchor.state_dict()} if self.anchor is not None else {}),
        }

    def load_state_dict(self, sd: dict) -> None:
        self.actor_opt.load_state_dict(sd["actor_opt"])
        self.critic_opt.load_state_dict(sd["critic_opt"])
        self.value_norm.load_state_dict(sd["value_norm"])
        self.num_updates = int(sd.get("num_updates", 0))
        if self.anchor is not None and "anchor" in sd:
            self.anchor.load_state_dict(sd["anchor"])
