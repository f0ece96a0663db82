"""End-to-end PPO throughput (env samples per second, collection + update) on this machine.

For the `cpu` preset and for the paper-size network (1024-512 actor and critic, the paper
preset's PPO settings at the cpu preset's env count), and in the same run the raw
`mujoco.batch` stepping rate of the same model with the same substeps and env count. The last
line is the ratio end-to-end / raw physics for the cpu preset.

    python benchmarks/train_throughput.py [--iterations 6] [--clip walk]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time

import mujoco
import numpy as np
import torch

from polymimic.learn.config import make_config
from polymimic.learn.train import PPOTrainer
from polymimic.sim.base import SimConfig
from polymimic.sim.cpu import build_model


def raw_physics_rate(num_envs: int, sim: SimConfig, seconds: float = 5.0) -> float:
    """Control steps/s of mujoco.batch alone: write ctrl, step `substeps`, nothing else."""
    model = build_model(sim)
    batch = mujoco.batch.Batch(model, num_envs, nthread=sim.nthread)
    ctrl = batch.bind("ctrl")
    rng = np.random.default_rng(0)
    steps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        ctrl[:] = rng.normal(0, 0.05, ctrl.shape)
        batch.step(nstep=sim.substeps)
        steps += 1
        if steps % 30 == 0:  # stand everyone up again, as env resets would
            batch.reset()
    return steps * num_envs / (time.perf_counter() - t0)


def ppo_rate(preset: str, overrides: list[str], clip: str, iterations: int) -> dict:
    cfg = make_config(
        preset,
        [*overrides, f"max_iterations={iterations}", "eval_every=1000000", "save_every=1000000"],
        clips=(clip,),
    )
    cfg.stop_on_success = False
    cfg.max_samples = 0
    cfg.max_minutes = 0
    with tempfile.TemporaryDirectory() as tmp:
        trainer = PPOTrainer(cfg, os.path.join(tmp, "run"), show_progress=False)
        trainer.train()
        import csv

        rows = list(csv.DictReader(open(os.path.join(tmp, "run", "metrics.csv"))))
    rows = rows[1:] or rows  # drop the warm-up iteration
    rates = [float(r["samples_per_s"]) for r in rows]
    collect = [float(r["collect_frac"]) for r in rows]
    return {
        "samples_per_s": float(np.median(rates)),
        "collect_frac": float(np.median(collect)),
        "num_envs": cfg.num_envs,
        "sim": SimConfig.from_dict(cfg.env.get("sim", {})),
        "actor": cfg.policy.actor_hidden,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--iterations", type=int, default=6)
    p.add_argument("--clip", default="walk")
    args = p.parse_args()
    print(f"machine: {platform.platform()}, {os.cpu_count()} CPUs, python {sys.version.split()[0]}")
    threads = torch.get_num_threads()
    print(f"torch {torch.__version__} ({threads} threads), mujoco {mujoco.__version__}")
    print(f"command: python benchmarks/train_throughput.py --iterations {args.iterations}")
    paper_net = [
        "policy.actor_hidden=(1024, 512)",
        "policy.critic_hidden=(1024, 512)",
        "ppo.epochs=1",
        "ppo.minibatches=8",
        "ppo.horizon=32",
    ]
    results = {
        "cpu preset": ppo_rate("cpu", [], args.clip, args.iterations),
        "paper-size network": ppo_rate("cpu", paper_net, args.clip, args.iterations),
    }
    cpu = results["cpu preset"]
    raw = raw_physics_rate(cpu["num_envs"], cpu["sim"])
    print(
        f"raw mujoco.batch: {raw:,.0f} control steps/s (N={cpu['num_envs']}, "
        f"{cpu['sim'].substeps} substeps of {cpu['sim'].timestep:.5f} s)"
    )
    for name, r in results.items():
        print(
            f"{name:>20}: {r['samples_per_s']:,.0f} samples/s end to end "
            f"(actor {r['actor']}, N={r['num_envs']}, collection {r['collect_frac']:.0%})"
        )
    print(f"ratio end-to-end / raw physics (cpu preset): {cpu['samples_per_s'] / raw:.3f}")


if __name__ == "__main__":
    main()
