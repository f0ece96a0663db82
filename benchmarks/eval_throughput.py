"""Evaluation cost on clips of mixed lengths: env-steps simulated against env-steps scored.

Runs ``polymimic eval``'s evaluation (nominal, plus ``--trials`` perturbed trials per clip) of a
checkpoint on every shipped clip and its first halves and quarters (``--crops``), so lengths
differ several-fold, once with the envs grouped by their step counts (the default) and once as
one batch (``grouped=False``, what the evaluator did before), and checks the results are
identical. Printed per mode: env-steps simulated (counted at the simulator), env-steps scored,
wall and CPU time, the time inside the actor (which always sees every env: see
:func:`polymimic.eval.core.run_groups`) and the process's peak memory so far. The machine may be
shared with other jobs: compare only figures of one run.

    python benchmarks/eval_throughput.py                      # the demo policy, 4 trials
    python benchmarks/eval_throughput.py --crops 1 --trials 16 --checkpoint walk
    python benchmarks/eval_throughput.py --threads 1    # a shared machine: no stalled thread
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import resource
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import torch
from _machine import cpu_name  # benchmarks/, the script's folder

from polymimic.dataset import clips_dir, demo_policy, resolve_checkpoint
from polymimic.eval.core import PerturbedEvalConfig, TrialPlan
from polymimic.eval.evaluate import evaluate_policy
from polymimic.motion.clip import ARRAY_FIELDS, load_clip, save_clip
from polymimic.motion.library import MotionLibrary
from polymimic.policy.loader import load_policy
from polymimic.sim.cpu import CpuSim


def cropped_clips(out: Path, shares: list[float]) -> list[str]:
    """Paths of every shipped clip's first ``share`` of frames, for each share."""
    paths = []
    for path in sorted(clips_dir().glob("*.npz")):
        clip = load_clip(path)
        for share in shares:
            frames = max(2, round(share * clip.num_frames))
            arrays = {f: getattr(clip, f)[:frames] for f in ARRAY_FIELDS}
            name = clip.name if share == 1 else f"{clip.name}_{share:g}"
            paths.append(str(save_clip(dataclasses.replace(clip, name=name, **arrays),
                                       out / f"{name}.npz")))  # fmt: skip
    return paths


def scored_steps(policy, clips: list[str], trials: PerturbedEvalConfig) -> int:
    """Env-steps the evaluation counts: its nominal and perturbed plans' steps."""
    durations = MotionLibrary.from_files(clips).durations
    dt = policy.env_config().sim.control_dt
    plans = (TrialPlan.nominal(durations, dt), TrialPlan.perturbed(durations, dt, trials))
    return sum(int(p.steps.sum()) for p in plans)


@contextmanager
def counted(actor):
    """{"env_steps": simulated by CpuSim.step, "actor_s": seconds in ``actor.act``} while open."""
    counts = {"env_steps": 0, "actor_s": 0.0}
    step, act = CpuSim.step, actor.act

    def counted_step(sim, pd_targets):
        counts["env_steps"] += sim.num_envs
        return step(sim, pd_targets)

    def timed_act(obs):
        t = time.perf_counter()
        out = act(obs)
        counts["actor_s"] += time.perf_counter() - t
        return out

    CpuSim.step, actor.act = counted_step, timed_act
    try:
        yield counts
    finally:
        CpuSim.step = step
        del actor.act  # the class's method again


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=None, help="default: the demo's unified policy")
    ap.add_argument("--trials", type=int, default=4, help="perturbed trials per clip")
    ap.add_argument("--crops", default="1,0.5,0.25", help="shares of each clip's frames")
    ap.add_argument("--modes", default="grouped,batch", help="grouped, batch or both")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: as is)")
    args = ap.parse_args()
    if args.threads:  # the actor's figures depend on it for batches of ~16-128 rows
        torch.set_num_threads(args.threads)
    checkpoint = resolve_checkpoint(args.checkpoint) if args.checkpoint else demo_policy()[1]
    policy = load_policy(checkpoint)
    if policy.env_config().backend != "cpu":
        sys.exit("this benchmark counts the cpu backend's steps")
    trials = PerturbedEvalConfig(trials=args.trials)
    print(f"# {platform.node()} {cpu_name()}, {os.cpu_count()} CPUs, "
          f"torch {torch.__version__} ({torch.get_num_threads()} threads)")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        clips = cropped_clips(Path(tmp), [float(s) for s in args.crops.split(",")])
        scored = scored_steps(policy, clips, trials)
        frames = sorted(int(n) for n in MotionLibrary.from_files(clips).num_frames)
        print(f"# {checkpoint.name}: {len(clips)} clips of {frames[0]}-{frames[-1]} frames, "
              f"{args.trials} trials each ({len(clips) * (args.trials + 1)} envs)")  # fmt: skip
        print(f"{'mode':<8} {'simulated':>10} {'scored':>8} {'ratio':>6} {'wall s':>7} "
              f"{'cpu s':>7} {'actor s':>8} {'peak MB':>8}")  # fmt: skip
        results = {}
        for mode in args.modes.split(","):
            with counted(policy.actor) as counts:
                wall, cpu = time.perf_counter(), time.process_time()
                results[mode] = evaluate_policy(policy, clips, trials, grouped=mode == "grouped")
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            simulated = counts["env_steps"]
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # so far
            print(f"{mode:<8} {simulated:>10} {scored:>8} {simulated / scored:>6.2f} {wall:>7.1f} "
                  f"{cpu:>7.1f} {counts['actor_s']:>8.1f} {peak:>8.0f}")  # fmt: skip
    if len(results) == 2:
        same = results["grouped"] == results["batch"]
        print(f"results identical: {same}")
        return 0 if same else 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
