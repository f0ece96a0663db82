"""Tracking-env throughput against the raw mujoco.batch stepping rate of the same model.

For each N: TrackingEnv.step with random actions (env steps/s), and, interleaved in the same
repeats, the raw rate: the same Batch construction (persistent, mjSTAGE_VEL), writing ctrl and
stepping ``substeps`` physics steps per control step, nothing else. So that both run in the same
physical regime (standing reference poses that fall under random targets), the raw loop starts
from the env's own states and restores them every ``episode_len`` steps (the env's mean
episode length under the same actions; restoring is a plain write of the state rows, untimed).
Also printed: the share of env.step time spent inside Batch.step, the main thread's CPU time
per step outside it (what the env's own tensor work costs, independent of what else runs on
the machine), and, interleaved in the same repeats, the raw rate at the legacy physics of the
earlier checkpoints (sim.base.LEGACY_SIM: 1/120 s x 4, armature 0.02). ``--preset cpu`` runs
the cpu training preset's env (residual actions, K = 2) instead of the defaults.

The last line is the env/raw ratio at N = 1024. Timings on a shared machine are noisy: env and
raw alternate in short repeats, the ratio is the median of the paired per-repeat ratios, and
rates are medians with the best (max) beside them.

    python benchmarks/env_throughput.py                       # N = 256, 512, 1024, 4096
    python benchmarks/env_throughput.py --preset cpu --clip walk --sizes 512 --action-std 0.1
    python benchmarks/env_throughput.py --sizes 1024 --repeats 7
    python benchmarks/env_throughput.py --soak 10000 --sizes 256   # NaN soak test (slow)
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
import time

import mujoco
import numpy as np
import torch
from mujoco.batch import Batch

from polymimic.env.check import demo_clip
from polymimic.env.tracking import TrackingEnv, TrackingEnvConfig
from polymimic.learn.config import make_config
from polymimic.motion.library import MotionLibrary
from polymimic.sim.base import LEGACY_SIM
from polymimic.sim.cpu import build_model

STAGE_VEL = int(mujoco.mjtStage.mjSTAGE_VEL)


def make_library(clip: str) -> MotionLibrary:
    if clip == "demo":
        return MotionLibrary([demo_clip()])
    return MotionLibrary.from_names([clip])


def random_actions(n: int, gen: torch.Generator, std: float) -> torch.Tensor:
    if std <= 0:
        return torch.rand(n, 69, generator=gen) * 2 - 1
    return torch.randn(n, 69, generator=gen) * std


def time_env(env: TrackingEnv, steps: int, gen, std: float) -> tuple[float, float, float, float]:
    """(env steps/s, share of time in Batch.step, main-thread CPU s per step outside
    Batch.step, mean episode length in steps)."""
    batch = env.sim.batch
    inner, inner_cpu = [0.0], [0.0]
    step_fn = batch.step

    def timed_step(*a, **k):
        t, c = time.perf_counter(), time.thread_time()
        step_fn(*a, **k)
        inner[0] += time.perf_counter() - t
        inner_cpu[0] += time.thread_time() - c

    actions = [random_actions(env.num_envs, gen, std) for _ in range(8)]
    batch.step = timed_step  # instance attribute shadows the method; removed below
    ends = 0
    try:
        t0, c0 = time.perf_counter(), time.thread_time()
        for i in range(steps):
            _, _, term, trunc, _ = env.step(actions[i % 8])
            ends += int((term | trunc).sum())
        wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
    finally:
        del batch.step
    ep_len = steps * env.num_envs / max(ends, 1)
    return steps * env.num_envs / wall, inner[0] / wall, (cpu - inner_cpu[0]) / steps, ep_len


def time_raw(batch: Batch, start_state: np.ndarray, steps: int, substeps: int, targets,
             episode_len: int) -> float:  # fmt: skip
    ctrl = batch.bind("ctrl")
    batch.state[:] = start_state
    total = 0.0
    for i in range(steps):
        if i and i % episode_len == 0:
            batch.state[:] = start_state  # untimed: back to standing reference poses
        t = time.perf_counter()
        ctrl[:] = targets[i % len(targets)]
        batch.step(nstep=substeps, stage=STAGE_VEL)
        total += time.perf_counter() - t
    return steps * batch.nsim / total


def soak(env: TrackingEnv, steps: int, gen) -> None:
    t0 = time.perf_counter()
    bad = 0
    for i in range(steps):
        obs, r, *_ = env.step(random_actions(env.num_envs, gen, 0.0))
        if not (torch.isfinite(obs).all() and torch.isfinite(r).all()):
            bad += 1
        if (i + 1) % 1000 == 0:
            print(f"  soak step {i + 1}: non-finite steps so far {bad}, "
                  f"divergences {env.sim.divergence_count}", flush=True)  # fmt: skip
    print(f"soak: {steps} steps x {env.num_envs} envs in {time.perf_counter() - t0:.1f} s; "
          f"steps with NaN/inf in obs or reward: {bad}; divergences reset: "
          f"{env.sim.divergence_count}")  # fmt: skip


def _iqr(x) -> str:
    if len(x) < 4:
        return "n/a"
    qs = statistics.quantiles(x, n=4)
    return f"{qs[0]:.2f}-{qs[2]:.2f}"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024, 4096])
    p.add_argument("--preset", choices=("default", "cpu"), default="default",
                   help="TrackingEnvConfig's defaults or the cpu preset's env")  # fmt: skip
    p.add_argument("--steps", type=int, default=12, help="control steps per timed repeat")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--clip", default="demo", help="clip name, or 'demo' (synthetic)")
    p.add_argument("--action-std", type=float, default=0.0,
                   help="0: uniform in [-1, 1]; > 0: Gaussian of this std")  # fmt: skip
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    p.add_argument("--env-threads", type=int, default=1, help="TrackingEnvConfig.torch_threads")
    p.add_argument("--num-future", type=int, default=2)
    p.add_argument("--soak", type=int, default=0, help="run this many random steps, check NaN")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs; python {platform.python_version()}, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), mujoco {mujoco.__version__}")  # fmt: skip
    print(f"load average at start: {os.getloadavg()[0]:.2f} (other processes share the CPUs)")
    print("command: python " + " ".join([sys.argv[0], *(argv or sys.argv[1:])]))
    library = make_library(args.clip)
    cfg = TrackingEnvConfig() if args.preset == "default" else make_config("cpu").env
    cfg = dataclasses.replace(cfg, num_future=args.num_future, torch_threads=args.env_threads)
    legacy_sim = dataclasses.replace(cfg.sim, **LEGACY_SIM)
    actions_kind = "uniform [-1, 1]" if args.action_std <= 0 else f"N(0, {args.action_std}^2)"
    print(f"clip {library.clip_names[0]}, {args.preset} env ({cfg.action_mode} actions), "
          f"K = {args.num_future}, actions {actions_kind}, env torch threads {args.env_threads}, "
          f"physics {cfg.sim.substeps} x {cfg.sim.timestep:.6f} s, armature {cfg.sim.armature:g} "
          f"(legacy: {legacy_sim.substeps} x {legacy_sim.timestep:.6f} s, armature "
          f"{legacy_sim.armature:g}), obs dim {358 + 433 * args.num_future}")  # fmt: skip
    gen = torch.Generator().manual_seed(0)
    ratio_1024 = None
    for n in args.sizes:
        env = TrackingEnv(library, n, cfg)
        env.reset()
        if args.soak:
            soak(env, args.soak, gen)
            continue
        time_env(env, 5, gen, args.action_std)  # warm-up
        start_state = env.sim.batch.state.copy()
        raw = Batch(build_model(cfg.sim), n, nthread=cfg.sim.nthread, persistent=True)
        legacy = Batch(build_model(legacy_sim), n, nthread=cfg.sim.nthread, persistent=True)
        targets = [env._pd_targets(random_actions(n, gen, args.action_std)).double().numpy()
                   for _ in range(8)]  # fmt: skip
        env_rates, raw_rates, legacy_rates, ratios, shares, outside, lens = ([] for _ in range(7))
        for _ in range(args.repeats):
            rate, share, cpu_outside, ep = time_env(env, args.steps, gen, args.action_std)
            lens.append(ep)
            ep_len = max(1, int(round(statistics.median(lens))))
            raw_rate = time_raw(raw, start_state, args.steps, cfg.sim.substeps, targets, ep_len)
            legacy_rates.append(time_raw(legacy, start_state, args.steps, legacy_sim.substeps,
                                         targets, ep_len))  # fmt: skip
            env_rates.append(rate)
            raw_rates.append(raw_rate)
            ratios.append(rate / raw_rate)  # paired: both ran within the same ~second
            shares.append(share)
            outside.append(cpu_outside)
        e, r, q = (statistics.median(x) for x in (env_rates, raw_rates, ratios))
        print(
            f"N={n:5d}: env {e:6.0f} steps/s (max {max(env_rates):.0f}) | raw batch {r:6.0f} "
            f"steps/s (max {max(raw_rates):.0f}; legacy physics "
            f"{statistics.median(legacy_rates):.0f}) | env/raw {q:.3f} (median of {len(ratios)} "
            f"paired repeats, IQR {_iqr(ratios)}) | "
            f"time in Batch.step {statistics.median(shares):.0%}, outside it "
            f"{statistics.median(outside) * 1e3:.1f} ms CPU per step | mean episode "
            f"{statistics.median(lens):.1f} steps | divergences {env.sim.divergence_count}",
            flush=True,
        )
        if n == 1024:
            ratio_1024 = q
        del env, raw, legacy
    if ratio_1024 is not None:
        print(f"env/raw ratio at N=1024: {ratio_1024:.3f}")


if __name__ == "__main__":
    main()
