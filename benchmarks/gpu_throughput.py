"""Scaling benchmark: env steps/s and PPO samples/s, MuJoCo Warp (CUDA) against mujoco.batch (CPU).

For each backend and N envs it measures, on the same clip:

* build: constructing the simulator (for warp the first one includes loading or JIT-compiling
  the kernels: ~45 s the very first time on a machine, then cached in ~/.cache/warp);
* sim steps/s: ``sim.step(pd_targets)`` alone (PD targets around the reference pose, the state
  restored to the env's reset states before each repeat; the restore is not timed);
* env steps/s: ``TrackingEnv.step`` with random actions (the full env: reference queries,
  rewards, observations, resets);
* PPO samples/s: ``PPOTrainer`` collect + update iterations (``--preset``, ``num_envs`` = N),
  the env built from ``TrainConfig.env = {"backend": "warp", "device": ...}`` for warp.

Rates are medians over ``--repeats`` timed repeats after one warm-up. A measurement that cannot
run (say, the env or the learner not yet moving its tensors to the GPU) prints ``n/a`` with the
reason below the table instead of stopping the benchmark.

    python benchmarks/gpu_throughput.py                       # warp (cuda:0) + cpu, N=1024..16384
    python benchmarks/gpu_throughput.py --backends warp --sizes 4096 --ppo-iters 5
    python benchmarks/gpu_throughput.py --quick --device cpu  # smoke test without a GPU

Without a CUDA device it stops with a message unless ``--device cpu`` (warp's CPU device, 4-10x
slower than the cpu backend: for checking the code path, at tiny sizes) or ``--backends cpu``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
import traceback

import mujoco
import torch
from _machine import cpu_name  # benchmarks/, the script's folder

from polymimic.sim.base import SimConfig, make_sim
from polymimic.sim.warp import cuda_available, warp_available

SIZES = [1024, 4096, 16384]


def machine_info(device: str) -> list[str]:
    cpu = cpu_name()
    lines = [
        f"machine: {platform.platform()}; {cpu}; {os.cpu_count()} CPUs; load average "
        f"{os.getloadavg()[0]:.2f}",
        f"python {platform.python_version()}, torch {torch.__version__} "
        f"(cuda {torch.version.cuda}), mujoco {mujoco.__version__}",
    ]
    if warp_available():
        import mujoco_warp
        import warp as wp

        lines.append(f"mujoco_warp {mujoco_warp.__version__}, warp {wp.__version__}")
        if device.startswith("cuda") and cuda_available():
            index = int(device.split(":")[1]) if ":" in device else 0
            p = torch.cuda.get_device_properties(index)
            drv, tk = wp.get_cuda_driver_version(), wp.get_cuda_toolkit_version()
            lines.append(
                f"gpu: {p.name}, {p.total_memory / 2**30:.0f} GiB; CUDA driver {drv}, "
                f"warp toolkit {tk}; conditional graphs {wp.is_conditional_graph_supported()}"
            )
    else:
        lines.append("mujoco_warp: not installed")
    return lines


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize(torch.device(device))


def median_rate(fn, count: int, repeats: int, device: str) -> float:
    fn()  # warm-up
    rates = []
    for _ in range(repeats):
        sync(device)
        t = time.perf_counter()
        fn()
        sync(device)
        rates.append(count / (time.perf_counter() - t))
    return statistics.median(rates)


def env_overrides(backend: str, device: str) -> dict:
    """TrainConfig.env for a backend (cpu: the defaults, so that it runs without the wiring)."""
    return {} if backend == "cpu" else {"backend": backend, "device": device}


def measure(backend: str, device: str, n: int, args, library, notes: list[str]) -> dict:
    from polymimic.env.tracking import TrackingEnv, TrackingEnvConfig

    device = device if backend == "warp" else "cpu"
    row = {"backend": backend, "device": device, "N": n}

    def note(what: str, e: BaseException) -> str:
        notes.append(f"[{len(notes) + 1}] {backend} N={n} {what}: {type(e).__name__}: {e}")
        if args.verbose:
            traceback.print_exc()
        return f"n/a [{len(notes)}]"

    env_cfg = TrackingEnvConfig(action_mode="residual", num_future=2)
    sim_cfg = SimConfig()
    t = time.perf_counter()
    try:
        sim = make_sim(n, sim_cfg, backend=backend, device=device)
    except Exception as e:  # reported in the table
        row["build"] = note("build", e)
        return row
    row["build"] = f"{time.perf_counter() - t:.1f}"
    dev = torch.device(device)
    gen = torch.Generator(device="cpu").manual_seed(0)

    env = None
    try:
        env = TrackingEnv(library, n, env_cfg, sim=sim)
        env.reset()
        env.sync_kinematics()
        q0, qv0 = sim.qpos.clone(), sim.qvel.clone()
        base = q0[:, 7:].float()
    except Exception as e:
        row["sim"] = row["env"] = note("env reset", e)
        env = None
        q0 = qv0 = None
        base = torch.zeros(n, 69, device=dev)
    targets = [
        (base + 0.1 * torch.randn(n, 69, generator=gen).to(dev)).contiguous() for _ in range(8)
    ]
    ids = torch.arange(n, device=dev)

    def sim_run():
        if q0 is not None:
            sim.set_state(ids, q0, qv0)
        for i in range(args.steps):
            sim.step(targets[i % 8])

    if "sim" not in row:
        try:
            row["sim"] = f"{median_rate(sim_run, args.steps * n, args.repeats, device):.0f}"
        except Exception as e:
            row["sim"] = note("sim.step", e)
    if env is not None:
        actions = [torch.randn(n, 69, generator=gen).mul(0.3).to(dev) for _ in range(8)]

        def env_run():
            for i in range(args.steps):
                env.step(actions[i % 8])

        try:
            row["env"] = f"{median_rate(env_run, args.steps * n, args.repeats, device):.0f}"
        except Exception as e:
            row["env"] = note("env.step", e)
    row["div"] = str(sim.divergence_count)
    return row


def measure_ppo_row(row: dict, args, notes: list[str]) -> None:
    backend, device, n = row["backend"], row["device"], row["N"]
    try:
        row["ppo"], row["collect"] = measure_ppo(backend, device, n, args)
    except Exception as e:  # reported in the table
        notes.append(f"[{len(notes) + 1}] {backend} N={n} PPO: {type(e).__name__}: {e}")
        if args.verbose:
            traceback.print_exc()
        row["ppo"] = f"n/a [{len(notes)}]"


def measure_ppo(backend: str, device: str, n: int, args) -> tuple[str, str]:
    from polymimic.learn.config import make_config
    from polymimic.learn.ppo import RolloutBuffer
    from polymimic.learn.train import PPOTrainer

    cfg = make_config(args.preset, num_envs=n, clips=(args.clip,), eval_every=10**9,
                      save_every=10**9, env=env_overrides(backend, device))  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        trainer = PPOTrainer(cfg, tmp, show_progress=False)
        env = trainer.env
        horizon = cfg.ppo.horizon
        buf = RolloutBuffer(horizon, n, env.obs_dim, env.act_dim)
        obs = env.reset()
        rates, shares = [], []
        for it in range(args.ppo_iters + 1):  # the first one warms up
            buf.step = 0
            sync(device)
            t = time.perf_counter()
            obs, _ = trainer.collect(buf, obs)
            sync(device)
            t_collect = time.perf_counter() - t
            trainer.ppo.update(buf)
            sync(device)
            wall = time.perf_counter() - t
            if it:
                rates.append(horizon * n / wall)
                shares.append(t_collect / wall)
        trainer.tb.close()
    return f"{statistics.median(rates):.0f}", f"{statistics.median(shares):.0%}"


def print_table(rows: list[dict]) -> None:
    cols = [
        ("backend", "backend"),
        ("device", "device"),
        ("N", "N"),
        ("build", "build s"),
        ("sim", "sim steps/s"),
        ("env", "env steps/s"),
        ("ppo", "PPO samples/s"),
        ("collect", "collect share"),
        ("div", "divergences"),
    ]
    cells = [[str(r.get(k, "-")) for k, _ in cols] for r in rows]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, (_, h) in enumerate(cols)]
    print("  ".join(h.ljust(w) for (_, h), w in zip(cols, widths, strict=True)).rstrip())
    for c in cells:
        print("  ".join(v.ljust(w) for v, w in zip(c, widths, strict=True)).rstrip())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--backends", nargs="+", default=["warp", "cpu"], choices=["warp", "cpu"])
    p.add_argument("--device", default="cuda:0", help="warp device: cuda:K (default) or cpu")
    p.add_argument("--sizes", type=int, nargs="+", default=None, help=f"default {SIZES}")
    p.add_argument("--steps", type=int, default=None, help="control steps per timed repeat")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--ppo-iters", type=int, default=None, help="timed PPO iterations (0: skip)")
    p.add_argument("--preset", default=None, help="TrainConfig preset for PPO (default paper)")
    p.add_argument("--clip", default="walk")
    p.add_argument("--quick", action="store_true", help="tiny sizes and runs (smoke test)")
    p.add_argument("--verbose", action="store_true", help="print tracebacks of n/a entries")
    args = p.parse_args(argv)
    quick = args.quick
    defaults = dict(sizes=[8] if quick else SIZES, steps=4 if quick else 32,
                    repeats=1 if quick else 5, ppo_iters=1 if quick else 3,
                    preset="tiny" if quick else "paper")  # fmt: skip
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)

    if "warp" in args.backends:
        if not warp_available():
            print('error: mujoco_warp is not installed: pip install "mujoco-warp~=4.0.0"',
                  file=sys.stderr)  # fmt: skip
            return 2
        if args.device != "cpu" and not cuda_available():
            import warp as wp

            print(
                f"error: --device {args.device}: CUDA is not available here (warp sees "
                f"{wp.get_cuda_device_count()} CUDA device(s); torch {torch.__version__} "
                f"cuda available: {torch.cuda.is_available()}). This benchmark needs an NVIDIA "
                "GPU with its driver and a CUDA build of torch. Use --device cpu (with --quick) "
                "to smoke-test the warp code path on CPU, or --backends cpu.",
                file=sys.stderr,
            )
            return 2
        if args.device == "cpu" and max(args.sizes) > 64:
            print("note: warp on its CPU device is 4-10x slower than the cpu backend; large N "
                  "will take long", file=sys.stderr)  # fmt: skip

    for line in machine_info(args.device):
        print(line)
    given = sys.argv[1:] if argv is None else list(argv)
    print("command: python " + " ".join([sys.argv[0], *given]))
    sc = SimConfig()
    print(f"clip {args.clip}; {args.steps} control steps x {args.repeats} repeats per rate; "
          f"PPO preset {args.preset}, {args.ppo_iters} timed iterations; "
          f"sim {sc.substeps} x {sc.timestep:.6f} s per control step")  # fmt: skip
    from polymimic.motion.library import MotionLibrary

    library = MotionLibrary.from_names([args.clip])
    rows, notes = [], []
    for backend in args.backends:
        for n in args.sizes:
            row = measure(backend, args.device, n, args, library, notes)  # frees its sim
            if args.ppo_iters > 0:
                measure_ppo_row(row, args, notes)
            rows.append(row)
            print(f"  done: {backend} N={n}", flush=True)
    print()
    print_table(rows)
    for line in notes:
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
