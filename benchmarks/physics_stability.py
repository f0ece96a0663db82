"""Which physics rates hold this humanoid stable, and why: divergence and falls per setting.

For each physics setting (timestep x substeps for 30 Hz control, plus variants of the joint
armature, the contact time constant and the integrator) the humanoid starts in the first frame
of a shipped clip and is driven, for ``--seconds`` of simulated time, by PD targets redrawn
every control step:

- ``hold``: targets = the start pose's hinge angles (PD-holding the reference pose);
- ``U(+-a)``: the start pose + uniform noise of half-width a rad, redrawn each control step
  (exploration-like targets, the protocol of the table in ``polymimic/sim/cpu.py``).

Reported per setting and protocol: the share of envs that diverged (NaN/inf, |qvel| > 1e3, or a
MuJoCo instability warning), the share that fell (pelvis below 0.5 of its start height at the
end; only meaningful for ``hold``), the pelvis height drop after 1 s of ``hold`` (mm) and the
raw cost of one control step (us per env, this machine, whatever else is running).

    python benchmarks/physics_stability.py                  # the default table (~1 min)
    python benchmarks/physics_stability.py --envs 256 --seconds 5
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import mujoco
import numpy as np
from mujoco.batch import Batch, SimulationError

from polymimic.dataset import resolve_clip
from polymimic.motion.clip import load_clip
from polymimic.sim.base import SimConfig
from polymimic.sim.cpu import build_model

STAGE_VEL = int(mujoco.mjtStage.mjSTAGE_VEL)
BAD = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                        mujoco.mjtWarning.mjWARN_BADQACC)]  # fmt: skip
CONTROL_DT = 1.0 / 30.0

# name: (timestep, substeps, armature, contact timeconst or None, integrator or None)
SETTINGS = {
    "1/120 x 4, armature 0.02 (before)": (1 / 120, 4, 0.02, None, None),
    "1/60 x 2, armature 0.02": (1 / 60, 2, 0.02, None, None),
    "1/60 x 2, armature 0.02, solref 0.04": (1 / 60, 2, 0.02, 0.04, None),
    "1/60 x 2, armature 0.02, implicit": (1 / 60, 2, 0.02, None, "implicit"),
    "1/60 x 2, armature 0.05": (1 / 60, 2, 0.05, None, None),
    "1/60 x 2, armature 0.1": (1 / 60, 2, 0.1, None, None),
    "1/60 x 2, armature 0.15 (default)": (1 / 60, 2, 0.15, None, None),
    "1/90 x 3, armature 0.02": (1 / 90, 3, 0.02, None, None),
}


def make_model(timestep, armature, timeconst, integrator) -> mujoco.MjModel:
    model = build_model(SimConfig(timestep=timestep, armature=armature))
    if timeconst is not None:
        model.geom_solref[:, 0] = timeconst
    if integrator is not None:
        model.opt.integrator = int(getattr(mujoco.mjtIntegrator, f"mjINT_{integrator.upper()}"))
    return model


def run(model, substeps, qpos0, noise, n, seconds, seed) -> dict:
    rng = np.random.default_rng(seed)
    batch = Batch(model, n, nthread=0, persistent=True)
    qpos, qvel, ctrl = batch.bind("qpos"), batch.bind("qvel"), batch.bind("ctrl")
    xpos = batch.bind("xpos")
    qpos[:] = qpos0
    qvel[:] = 0.0
    ctrl[:] = qpos0[7:]
    batch.forward(None, stage=STAGE_VEL)
    z0 = float(qpos0[2])
    diverged = np.zeros(n, bool)
    steps = round(seconds / CONTROL_DT)
    drop_1s = None
    t0 = time.perf_counter()
    for k in range(steps):
        ctrl[:] = qpos0[7:] + (rng.uniform(-noise, noise, ctrl.shape) if noise else 0.0)
        for _ in range(substeps):
            try:
                batch.step(None)
            except SimulationError as e:  # a state MuJoCo refuses counts as diverged
                diverged[np.asarray(e.ids)] = True
        bad = ~np.isfinite(qvel).all(1) | (np.abs(qvel).max(1) > 1e3)
        diverged |= bad | batch.warning[:, BAD, 1].any(axis=1)  # MuJoCo resets warned envs
        if k == round(1.0 / CONTROL_DT) - 1:
            drop_1s = 1000 * (z0 - np.median(qpos[~diverged, 2])) if (~diverged).any() else None
    wall = time.perf_counter() - t0
    pelvis_z = xpos[:, 1, 2]
    fell = (~diverged) & (pelvis_z < 0.5 * z0)
    return {
        "diverged": float(diverged.mean()),
        "fell": float(fell.mean()),
        "drop_1s_mm": drop_1s,
        "us_per_env_step": 1e6 * wall / (steps * n),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--clip", default="walk")
    p.add_argument("--noise", default="0,0.5,1.0,3.1416", help="target noise half-widths, rad")
    args = p.parse_args()
    qpos0 = load_clip(resolve_clip(args.clip)).qpos[0].astype(np.float64)
    noises = [float(x) for x in args.noise.split(",")]
    print(f"# {platform.node()} ({os.cpu_count()} CPUs), mujoco {mujoco.__version__}, "
          f"{args.envs} envs x {args.seconds} s from {args.clip}[0]; control 30 Hz")  # fmt: skip
    print("# python benchmarks/physics_stability.py " + " ".join(
        f"--{k} {v}" for k, v in vars(args).items()))  # fmt: skip
    head = " | ".join(("hold" if a == 0 else f"U(+-{a:g})") for a in noises)
    print(f"| setting | {head} (diverged / fell) | drop after 1 s hold | us per env step |")
    print("|---|" + "---|" * len(noises) + "---|---|")
    for name, (dt, sub, arm, tc, integ) in SETTINGS.items():
        model = make_model(dt, arm, tc, integ)
        cells, drop, cost = [], None, []
        for a in noises:
            r = run(model, sub, qpos0, a, args.envs, args.seconds, seed=0)
            cells.append(f"{100 * r['diverged']:.0f} % / {100 * r['fell']:.0f} %")
            cost.append(r["us_per_env_step"])
            if a == 0:
                drop = r["drop_1s_mm"]
        drop_txt = f"{drop:.1f} mm" if drop is not None else "-"
        print(f"| {name} | " + " | ".join(cells) + f" | {drop_txt} | {min(cost):.0f} |")


if __name__ == "__main__":
    main()
