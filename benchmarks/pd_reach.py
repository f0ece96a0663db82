"""Can the policy's PD targets produce the torques a clip needs? Inverse dynamics on each clip.

    python benchmarks/pd_reach.py [CLIP ...] [--reach RAD]   (default: every clip of accad31)

A residual policy sets each hinge's PD target to the next reference angle plus at most
``reach = residual_scale * action_clip`` rad (0.5 with the defaults). To follow the reference
exactly, hinge j at frame t needs the torque ``tau`` of MuJoCo's inverse dynamics (``mj_inverse``
at the clip's qpos, qvel and central-difference qacc, contacts included), so its PD target
must be ``q + (tau + kd * qdot) / kp``: with kd / kp = 0.1 s on this humanoid, the damping alone
asks for 0.1 rad of target lead per rad/s of joint speed, of which the next frame's reference
gives only 1/30 s. This prints, per clip, the share of frames where some hinge needs a target
beyond ``reach`` (and beyond 2 x reach) from the next reference frame, legs (hips, knees,
ankles) apart, and the hinge that is most often out of reach.

Kinematics and one ``mj_inverse`` per frame: seconds. The contact forces of ``mj_inverse`` come
from the reference's own floor penetrations (MuJoCo's soft contacts), so for takes that lie,
crawl or kneel the torso and arm figures are rough; the swing-leg figures need no contact.

Measured 2026-12-24 on the 31 ACCAD takes at reach 0.5 rad: ``run`` (C03_Run, one 5 m/s
stride) needs more on 85 % of its frames, all of them legs (each knee on 26-35 %, up to 0.77
rad); the legs of no other take on more than 23 % (crouch_to_lie, in contact), of the other
runs on at most 14 % (walk_to_run). The arms and torso of lie, crawl, crouch and crouch_to_walk
are out of reach on 27-57 % of frames, contact artefacts: their experts track. At 1.0 rad no
take's legs are out of reach on more than 3 % of frames (run: none).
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

LEG_HINGES = np.array(
    [i for i, j in enumerate(humanoid.JOINT_NAMES) if j.split("_")[1] in ("Hip", "Knee", "Ankle")]
)


def needed_target_offsets(model: mujoco.MjModel, clip: Clip) -> np.ndarray:
    """(T - 2, 69) rad: the PD target each hinge needs at frames 1..T-2, minus the next
    reference frame's angle (what a residual action must add)."""
    data = mujoco.MjData(model)
    qacc = np.gradient(clip.qvel, 1.0 / clip.fps, axis=0)
    out = np.empty((clip.num_frames - 2, humanoid.NUM_DOF))
    for t in range(1, clip.num_frames - 1):
        data.qpos[:], data.qvel[:], data.qacc[:] = clip.qpos[t], clip.qvel[t], qacc[t]
        mujoco.mj_inverse(model, data)
        tau = data.qfrc_inverse[6:]
        target = clip.qpos[t, 7:] + (tau + humanoid.KD * clip.qvel[t, 6:]) / humanoid.KP
        out[t - 1] = target - clip.qpos[t + 1, 7:]
    return out


def reach_row(name: str, offsets: np.ndarray, reach: float) -> dict:
    need = np.abs(offsets)
    out_of_reach = need > reach
    worst = int(np.argmax(out_of_reach.mean(axis=0)))
    return {
        "clip": name,
        "frames": len(need),
        "any": float(out_of_reach.any(axis=1).mean()),
        "legs": float(out_of_reach[:, LEG_HINGES].any(axis=1).mean()),
        "legs_2x": float((need[:, LEG_HINGES] > 2 * reach).any(axis=1).mean()),
        "worst_hinge": humanoid.JOINT_NAMES[worst],
        "worst_share": float(out_of_reach[:, worst].mean()),
        "worst_max_rad": float(need[:, worst].max()),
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
    print(f"reach {args.reach:g} rad; physics {env.sim.physics_text()}; kd/kp 0.1 s")
    print(f"{'clip':18s} frames  any    legs   legs>2x  most often out of reach (share, max rad)")
    for name in expand_clips(args.clips):
        clip = load_clip(resolve_clip(name))
        r = reach_row(name, needed_target_offsets(model, clip), args.reach)
        print(
            f"{r['clip']:18s} {r['frames']:6d}  {r['any']:.2f}   {r['legs']:.2f}   "
            f"{r['legs_2x']:.2f}     {r['worst_hinge']} ({r['worst_share']:.2f}, "
            f"{r['worst_max_rad']:.2f})"
        )


if __name__ == "__main__":
    main()
