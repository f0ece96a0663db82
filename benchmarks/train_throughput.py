"""End-to-end PPO throughput (env samples per second, collection + update) on this machine.

For the `cpu` preset and for the paper-size network (1024-512 actor and critic, the paper
preset's PPO settings at the cpu preset's env count), with the share of wall time in the
physics (`Batch.step`) and the share of `TrackingEnv.step` spent outside it; and in the same
run the raw `mujoco.batch` stepping rate of the same model and env count at the default physics
(SimConfig) and at the legacy physics of the earlier checkpoints (sim.base.LEGACY_SIM),
alternating in short rounds. The last line is the ratio end-to-end / raw physics (default
settings) for the cpu preset. ``--bf16`` adds the cpu preset with ``ppo.bf16=True``. And the
update alone: its time, its FLOP rate (:func:`update_flops`) against the machine's matmul rate
at the update's biggest shape: near 100 %, a leaner update can only mean fewer FLOPs (epochs,
minibatch passes, layer widths), not a faster kernel.

    python benchmarks/train_throughput.py [--iterations 6] [--clip walk] [--threads 0] [--bf16]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import time

import mujoco
import numpy as np
import torch
from _machine import cpu_name  # benchmarks/, the script's folder

from polymimic.learn.config import make_config
from polymimic.learn.ppo import RolloutBuffer
from polymimic.learn.train import PPOTrainer
from polymimic.sim.base import LEGACY_SIM
from polymimic.sim.cpu import build_model


def raw_physics_rates(num_envs: int, sims: dict, seconds: float = 6.0) -> dict:
    """Control steps/s of mujoco.batch alone for each SimConfig (write ctrl, step `substeps`,
    nothing else), measured in alternating rounds of about a second each."""
    rng = np.random.default_rng(0)
    runs = {}
    for name, sim in sims.items():
        batch = mujoco.batch.Batch(build_model(sim), num_envs, nthread=sim.nthread)
        runs[name] = (batch, batch.bind("ctrl"), sim.substeps, [0, 0.0])
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        for batch, ctrl, substeps, acc in runs.values():
            t0 = time.perf_counter()
            for _ in range(30):
                ctrl[:] = rng.normal(0, 0.05, ctrl.shape)
                batch.step(nstep=substeps)
            batch.reset()  # stand everyone up again, as env resets would
            acc[0] += 30
            acc[1] += time.perf_counter() - t0
    return {name: acc[0] * num_envs / acc[1] for name, (*_, acc) in runs.items()}


def ppo_rate(preset: str, overrides: list[str], clip: str, iterations: int, threads: int) -> dict:
    """Samples/s of PPO iterations (collection + update) after one warm-up iteration."""
    cfg = make_config(preset, [*overrides, f"threads={threads}"], clips=(clip,))
    with tempfile.TemporaryDirectory() as tmp:
        trainer = PPOTrainer(cfg, os.path.join(tmp, "run"), show_progress=False)
        try:
            return _iterations(trainer, iterations)
        finally:
            trainer.tb.close()


def update_flops(trainer: PPOTrainer) -> float:
    """FLOPs of one PPO update of ``trainer``: per sample and epoch, the actor's and critic's
    forward passes, their weight gradients, and the input gradients of every layer but the
    first (the observations need none); 2 FLOPs per multiply-add."""
    macs_forward = macs_input_grads = 0
    for net in (trainer.actor.net, trainer.critic.net):
        layers = [m for m in net if isinstance(m, torch.nn.Linear)]
        macs_forward += sum(m.in_features * m.out_features for m in layers)
        macs_input_grads += sum(m.in_features * m.out_features for m in layers[1:])
    per_sample = 2 * (2 * macs_forward + macs_input_grads)
    ppo = trainer.cfg.ppo
    return per_sample * ppo.epochs * trainer.samples_per_rank_iteration


def gemm_rate(rows: int, inner: int, cols: int, seconds: float = 2.0) -> float:
    """FLOP/s of this machine's float32 matmul at the update's biggest shape (a minibatch
    through the first layer): what the update could reach if it were GEMMs only."""
    a, b = torch.randn(rows, inner), torch.randn(inner, cols)
    a @ b  # warm-up
    count, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        count += 1
    return 2 * rows * inner * cols * count / (time.perf_counter() - t0)


def _iterations(trainer: PPOTrainer, iterations: int) -> dict:
    cfg, env = trainer.cfg, trainer.env
    trainer.buffer = RolloutBuffer(cfg.ppo.horizon, cfg.num_envs, env.obs_dim, env.act_dim)
    physics, env_s = [0.0], [0.0]
    batch_step, env_step = env.sim.batch.step, env.step

    def timed_batch_step(*a, **k):
        t = time.perf_counter()
        batch_step(*a, **k)
        physics[0] += time.perf_counter() - t

    def timed_env_step(actions):
        t = time.perf_counter()
        out = env_step(actions)
        env_s[0] += time.perf_counter() - t
        return out

    env.sim.batch.step, env.step = timed_batch_step, timed_env_step
    obs = env.reset()
    obs, _ = trainer.iterate(obs)  # warm-up
    physics[0] = env_s[0] = 0.0
    collect = []
    t0 = time.perf_counter()
    for _ in range(iterations):
        obs, row = trainer.iterate(obs)
        collect.append(row["collect_frac"])
    wall = time.perf_counter() - t0
    update_s = []
    for _ in range(3):  # the update alone, on the last rollout
        t = time.perf_counter()
        trainer.ppo.update(trainer.buffer)
        update_s.append(time.perf_counter() - t)
    first = trainer.actor.net[0]
    mb = trainer.samples_per_rank_iteration // cfg.ppo.minibatches
    return {
        "update_s": float(np.median(update_s)),
        "update_flop_per_s": update_flops(trainer) / float(np.median(update_s)),
        "gemm_flop_per_s": gemm_rate(mb, first.in_features, first.out_features),
        "samples_per_s": iterations * trainer.samples_per_rank_iteration / wall,
        "collect_frac": float(np.median(collect)),
        "physics_frac": physics[0] / wall,
        "env_outside": 1 - physics[0] / env_s[0],
        "num_envs": cfg.num_envs,
        "sim": cfg.env.sim,
        "actor": cfg.policy.actor_hidden,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--iterations", type=int, default=6)
    p.add_argument("--clip", default="walk")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--bf16", action="store_true", help="also the cpu preset with ppo.bf16=True")
    args = p.parse_args()
    print(f"machine: {cpu_name()}, {os.cpu_count()} CPUs, {platform.platform()}, "
          f"python {sys.version.split()[0]}")  # fmt: skip
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__} ({torch.get_num_threads()} threads), mujoco "
          f"{mujoco.__version__}; load average at start {os.getloadavg()[0]:.2f}")  # fmt: skip
    print("command: python " + " ".join(sys.argv))
    paper_net = [
        "policy.actor_hidden=(1024, 512)",
        "policy.critic_hidden=(1024, 512)",
        "ppo.epochs=1",
        "ppo.minibatches=8",
        "ppo.horizon=32",
    ]
    runs = {"cpu preset": [], "paper-size network": paper_net}
    if args.bf16:
        runs["cpu preset, bf16"] = ["ppo.bf16=True"]
    results = {name: ppo_rate("cpu", o, args.clip, args.iterations, args.threads)
               for name, o in runs.items()}  # fmt: skip
    cpu = results["cpu preset"]
    sims = {"default": cpu["sim"], "legacy": dataclasses.replace(cpu["sim"], **LEGACY_SIM)}
    raw = raw_physics_rates(cpu["num_envs"], sims)
    for name, sim in sims.items():
        print(f"raw mujoco.batch, {name} physics: {raw[name]:,.0f} control steps/s "
              f"(N={cpu['num_envs']}, {sim.substeps} substeps of {sim.timestep:.5f} s, "
              f"armature {sim.armature:g})")  # fmt: skip
    for name, r in results.items():
        print(f"{name:>20}: {r['samples_per_s']:,.0f} samples/s end to end "
              f"(actor {r['actor']}, N={r['num_envs']}, collection {r['collect_frac']:.0%}, "
              f"physics {r['physics_frac']:.0%} of the wall time, env.step outside the "
              f"physics {r['env_outside']:.0%})")  # fmt: skip
    for name, r in results.items():
        print(f"{name:>20}: update {r['update_s'] * 1000:,.0f} ms per iteration, "
              f"{r['update_flop_per_s'] / 1e9:.1f} GFLOP/s = "
              f"{r['update_flop_per_s'] / r['gemm_flop_per_s']:.0%} of this machine's matmul "
              f"at the first layer's shape ({r['gemm_flop_per_s'] / 1e9:.1f} GFLOP/s)")  # fmt: skip
    print(f"ratio end-to-end / raw physics (cpu preset, default physics): "
          f"{cpu['samples_per_s'] / raw['default']:.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
