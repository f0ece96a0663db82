"""Can the policy's PD targets produce the torques a clip needs? Inverse dynamics on each clip.

    python benchmarks/pd_reach.py [CLIP ...] [--reach RAD]   (default: every clip of accad31)

A residual policy sets each hinge's PD target to the next reference angle plus at most
``reach = residual_scale * action_clip`` rad (0.5 with the defaults). To follow the reference
exactly, hinge j at frame t needs the torque ``tau`` of MuJoCo's inverse dynamics (``mj_inverse``
at the clip's qpos, qvel and central-difference qacc), so its PD target must be
``q + (tau + kd * (qdot + h * qacc)) / kp`` (``implicitfast`` damps the end-of-step velocity;
h the physics step): with kd / kp = 0.1 s on this humanoid the damping alone asks for 0.1 rad of
target lead per rad/s of joint speed, of which the next frame's reference gives 1/30 s. The
target is held over the control step's substeps; this evaluates it at the frame only.

Per clip: the share of frames where some hinge needs a target beyond ``reach`` (and beyond
2 x reach) from the next reference frame; the same for the hinges of a leg in swing (its
``foot_contacts`` all false), whose torques need no ground force; the hinge most often out of
reach; and the root's residual force over m g. ``mj_inverse``'s contact forces come from the
reference's own floor penetrations (MuJoCo's soft contacts), which rarely carry the body: a
residual near 1 m g means the stance torques are those of a body held up at its pelvis, so the
"any" column is rough wherever a body part is in contact; the swing column is not affected.

Measured 2026-12-24 on the 31 ACCAD takes (root residual median 0.76-1.15 m g on every take):
at reach 0.5 rad a swinging leg of ``run`` (C03_Run, one 5 m/s stride) is out of reach on 85 %
of its frames (the knees most often: 41 % of frames for R_Knee_y), of any other take on at most
12 % (walk_to_run, walk_to_stand); at 1.0 rad on at most 3 % of any take's frames (run: 0 %).
The run expert, trained at 0.5 rad, falls within 0.65 s on 15 of 16 perturbed trials; but
training it on at 1.0 rad alone did not help; at 1.0 rad with a 0.5 m training termination it
tracks (results/expert_ab_run_reach.md).
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np

from polymimic import humanoid
from polymimic.dataset import expand_clips, resolve_clip
from polymimic.env.tracking import TrackingEnvConfig
from polymimic.motion.clip import Clip, load_clip
from polymimic.sim.cpu import build_model

LEG_HINGES = {
    side: np.array([i for i, j in enumerate(humanoid.JOINT_NAMES) if j.startswith(side)
                    and j.split("_")[1] in ("Hip", "Knee", "Ankle", "Toe")])
    for side in ("L_", "R_")
}  # fmt: skip
FOOT_COLUMNS = {"L_": [0, 1], "R_": [2, 3]}  # Clip.foot_contacts: L_Ankle, L_Toe, R_Ankle, R_Toe


def needed_target_offsets(
    model: mujoco.MjModel, control_dt: float, clip: Clip
) -> tuple[np.ndarray, np.ndarray]:
    """At frames 1..T-2: (T - 2, 69) rad, the PD target each hinge needs minus the next
    reference frame's angle (what a residual action must add), and (T - 2,) the root's
    residual force over m g (what the floor contacts of ``mj_inverse`` leave unsupported)."""
    if not np.isclose(1.0 / clip.fps, control_dt):
        raise SystemExit(f"clip at {clip.fps:g} fps; the next frame must be the next control step")
    data = mujoco.MjData(model)
    qacc = np.gradient(clip.qvel, 1.0 / clip.fps, axis=0)
    weight = model.body_subtreemass[0] * -model.opt.gravity[2]
    offsets = np.empty((clip.num_frames - 2, humanoid.NUM_DOF))
    residual = np.empty(clip.num_frames - 2)
    for t in range(1, clip.num_frames - 1):
        data.qpos[:], data.qvel[:], data.qacc[:] = clip.qpos[t], clip.qvel[t], qacc[t]
        mujoco.mj_inverse(model, data)
        tau = data.qfrc_inverse[6:]
        damped_vel = clip.qvel[t, 6:] + model.opt.timestep * qacc[t, 6:]
        target = clip.qpos[t, 7:] + (tau + humanoid.KD * damped_vel) / humanoid.KP
        offsets[t - 1] = target - clip.qpos[t + 1, 7:]
        residual[t - 1] = np.linalg.norm(data.qfrc_inverse[:3]) / weight
    return offsets, residual


def reach_row(name: str, clip: Clip, offsets: np.ndarray, residual: np.ndarray, reach: float):
    need = np.abs(offsets)
    out = need > reach
    swing_out = np.zeros(len(need), dtype=bool)  # some hinge of a swinging leg out of reach
    for side, hinges in LEG_HINGES.items():
        swing = ~clip.foot_contacts[1:-1, FOOT_COLUMNS[side]].any(axis=1)
        swing_out |= swing & out[:, hinges].any(axis=1)
    worst = int(np.argmax(out.mean(axis=0)))
    legs = np.concatenate(list(LEG_HINGES.values()))
    return {
        "clip": name,
        "frames": len(need),
        "any": float(out.any(axis=1).mean()),
        "any_2x": float((need > 2 * reach).any(axis=1).mean()),
        "swing_leg": float(swing_out.mean()),
        "legs_max_rad": float(need[:, legs].max()),
        "worst_hinge": humanoid.JOINT_NAMES[worst],
        "worst_share": float(out[:, worst].mean()),
        "root_residual_mg": float(np.median(residual)),
    }


def main() -> None:
    env = TrackingEnvConfig()
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("clips", nargs="*", default=["accad31"])
    parser.add_argument(
        "--reach",
        type=float,
        default=env.residual_scale * env.action_clip,
        help="rad a residual action can move a PD target (default: residual_scale x action_clip)",
    )
    args = parser.parse_args()
    model = build_model(env.sim)
    kd_over_kp = np.unique(np.round(humanoid.KD / humanoid.KP, 6))
    print(f"reach {args.reach:g} rad; physics {env.sim.physics_text()}; kd/kp {kd_over_kp} s")
    print(f"{'clip':18s} frames  any   any>2x  swing leg  legs max rad  most often out of reach"
          "  root residual (median, m g)")  # fmt: skip
    for name in expand_clips(args.clips):
        clip = load_clip(resolve_clip(name))
        r = reach_row(
            name, clip, *needed_target_offsets(model, env.sim.control_dt, clip), args.reach
        )
        print(
            f"{r['clip']:18s} {r['frames']:6d}  {r['any']:.2f}  {r['any_2x']:.2f}    "
            f"{r['swing_leg']:.2f}       {r['legs_max_rad']:5.2f}        "
            f"{r['worst_hinge']:12s} ({r['worst_share']:.2f})   {r['root_residual_mg']:.2f}"
        )


if __name__ == "__main__":
    main()
