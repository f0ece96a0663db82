"""How far bf16 autocast moves the log-probability the PPO update recomputes for a rollout's own
actions (at the first minibatch the ratio should be exactly 1), for released policies.

    python benchmarks/bf16_logprob_error.py [--policies walk accad31] [--envs 256] [--steps 20]

Each policy drives its own envs (the clips it was trained on) for ``--steps`` steps; then the
action mean in fp32 and under bf16 autocast on the same observations, and the log-probability of
one sampled action under each. Prints the mean and largest |mean difference|, the spread of
the log-probability difference and the share of ratios outside PPO's clip [0.8, 1.2].
"""

from __future__ import annotations

import argparse

import torch

from polymimic.dataset import resolve_checkpoint
from polymimic.policy.loader import load_policy
from polymimic.policy.networks import gaussian_log_prob


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policies", nargs="+", default=["walk", "accad31"])
    ap.add_argument("--envs", type=int, default=256)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    torch.manual_seed(0)
    caps = torch.cpu.get_capabilities()
    print(f"cpu {caps.get('cpu_name')}: avx512_bf16 {caps.get('avx512_bf16')}, "
          f"amx_bf16 {caps.get('amx_bf16')}; torch {torch.__version__}")  # fmt: skip
    for name in args.policies:
        policy = load_policy(resolve_checkpoint(name))
        env = policy.make_env(num_envs=args.envs)
        obs = env.reset()
        obs = obs[0] if isinstance(obs, tuple) else obs
        actor = policy.actor
        with torch.no_grad():
            for _ in range(args.steps):
                mean, std = actor.act(obs)
                obs = env.step(mean + std * torch.randn_like(mean))[0]
            mean, std = actor.act(obs)
            actions = mean + std * torch.randn_like(mean)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                mean16, _ = actor.act_normalized(actor.normalizer(obs).to(torch.bfloat16))
            diff = (mean16.float() - mean).abs()
            dlogp = gaussian_log_prob(mean16.float(), std, actions) - gaussian_log_prob(
                mean, std, actions
            )
            ratio = dlogp.exp()
        print(f"{name}: action std {std.mean():.3f}; |mean bf16 - fp32| mean {diff.mean():.1e}, "
              f"max {diff.max():.1e}; log-prob difference sd {dlogp.std():.3f}; ratios outside "
              f"[0.8, 1.2]: {((ratio < 0.8) | (ratio > 1.2)).float().mean():.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
