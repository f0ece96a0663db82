"""Which way is up in a motion file, and turning a y-up source into our z-up world.

AMASS (SMPL-H and SMPL-X stage-ii) is z-up, but files in the same layouts also come y-up
(SMPL's own body frame, and exporters that keep it: ProtoMotions' SMPL-X walking example,
SAMP's MoSh++ pickles). Read as z-up, such a file lies on its side and travels upward.

:func:`detect_up` decides from the motion itself, on the qpos it gives when read as z-up:

- **floor**: the lowest body point of each frame, measured along a candidate up axis, stays
  on the floor along the true up axis (the spread between its 5th and 50th percentiles is a
  few cm; jumps, in the air less than half the time, do not count), and wanders with the
  travel and the pose along a horizontal one;
- **uprightness**: the mean unit vector from the ankles to the head points up for a standing,
  walking or crouching body (a lying or crawling one gives no verdict).

Each cue votes for an axis only when it is clear (below); y wins when a cue votes for it and
none for z, and likewise for z. Otherwise the file's nominal convention stands: z-up, or what
its own ``up_axis`` key says. The cues can disagree: a y-up crawl (head ahead, along the
source's z) and a z-up climb onto a box (the floor rises) look alike to them, so a conflict is
left undecided (z, the AMASS convention), and ``motions check`` flags a wrong result (its
floating and support figures); ``--up y`` then forces it.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch

from polymimic import humanoid
from polymimic.errors import UserError
from polymimic.rotations import axis_rotation, continuous_quats, matrix_to_quat, quat_to_matrix

UP_CHOICES = ("auto", "y", "z")
Y_UP_TO_Z_UP = axis_rotation(0, np.pi / 2)  # +90 deg about x: source +y -> our +z
MAX_FRAMES = 300  # detection looks at at most this many evenly spaced frames

# A cue votes for axis a over axis b when (floor) spread_a <= FLOOR_RATIO * spread_b and
# spread_b - spread_a >= FLOOR_MARGIN_M, or (uprightness) up_a > UPRIGHT_MIN and
# |up_b| < UPRIGHT_OTHER_MAX.
FLOOR_RATIO = 0.25
FLOOR_MARGIN_M = 0.02
FLOOR_PERCENTILES = (5, 50)
UPRIGHT_MIN = 0.7
UPRIGHT_OTHER_MAX = 0.3
_AXES = {"z": 2, "y": 1}


def body_positions(qpos: np.ndarray, model: mujoco.MjModel) -> np.ndarray:
    """World body origins (T', 24, 3) of at most MAX_FRAMES evenly spaced frames of qpos."""
    frames = np.unique(np.linspace(0, len(qpos) - 1, min(len(qpos), MAX_FRAMES)).astype(int))
    data = mujoco.MjData(model)
    pos = np.zeros((len(frames), humanoid.NUM_BODIES, 3))
    for i, t in enumerate(frames):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        pos[i] = data.xpos[1:]
    return pos


def up_evidence(body_pos: np.ndarray) -> dict:
    """Per candidate axis ("z", "y"): the floor spread [m] and the uprightness [-1, 1]."""
    b = humanoid.BODY_INDEX
    ankles = 0.5 * (body_pos[:, b["L_Ankle"]] + body_pos[:, b["R_Ankle"]])
    up = body_pos[:, b["Head"]] - ankles
    upright = (up / np.maximum(np.linalg.norm(up, axis=-1, keepdims=True), 1e-9)).mean(0)
    lowest = body_pos.min(axis=1)  # (T, 3): per frame, the lowest body origin along each axis
    low, high = np.percentile(lowest, FLOOR_PERCENTILES, axis=0)
    spread = high - low
    return {
        a: {"floor_spread_m": round(float(spread[i]), 4), "upright": round(float(upright[i]), 3)}
        for a, i in _AXES.items()
    }


def votes(evidence: dict) -> dict[str, set[str]]:
    """The axes each cue votes for: {"floor": {...}, "upright": {...}} of "y" / "z"."""
    out: dict[str, set[str]] = {"floor": set(), "upright": set()}
    for a, b in (("y", "z"), ("z", "y")):
        ea, eb = evidence[a], evidence[b]
        sa, sb = ea["floor_spread_m"], eb["floor_spread_m"]
        if sa <= FLOOR_RATIO * sb and sb - sa >= FLOOR_MARGIN_M:
            out["floor"].add(a)
        if ea["upright"] > UPRIGHT_MIN and abs(eb["upright"]) < UPRIGHT_OTHER_MAX:
            out["upright"].add(a)
    return out


def detect_up(evidence: dict) -> str | None:
    """The axis ("y" or "z") the voting cues agree on; None when none votes or they differ."""
    voted = set().union(*votes(evidence).values())
    return voted.pop() if len(voted) == 1 else None


def rotate_world(qpos: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """qpos (T, 76) with the whole motion rotated by a world rotation matrix (3, 3): the root
    position and orientation turn, the hinges stay."""
    out = np.array(qpos, dtype=np.float64)
    out[:, :3] = out[:, :3] @ rotation.T
    root = torch.from_numpy(rotation) @ quat_to_matrix(torch.from_numpy(out[:, 3:7]))
    out[:, 3:7] = continuous_quats(matrix_to_quat(root).numpy())
    return out


def orient_z_up(
    qpos: np.ndarray,
    up: str = "auto",
    stated: str | None = None,
    where: str = "",
    model: mujoco.MjModel | None = None,
) -> tuple[np.ndarray, dict]:
    """qpos read as z-up -> (qpos in our z-up world, what was decided and why, for the meta).

    ``up``: "y" or "z" forces the source's up axis; "auto" uses ``stated`` (the file's own
    ``up_axis``) if given, else :func:`detect_up`, else z.
    """
    if up not in UP_CHOICES:
        raise UserError(f"{where}: --up must be one of {', '.join(UP_CHOICES)}, got {up!r}")
    if up != "auto":
        source_up, how, evidence = up, "forced with --up", None
    elif stated is not None:
        source_up, how, evidence = stated, "the file's up_axis key", None
    else:
        evidence = up_evidence(body_positions(qpos, model or humanoid.load_model()))
        found = detect_up(evidence)
        source_up = found or "z"
        how = "detected" if found else "assumed (the detection was inconclusive)"
    if source_up == "y":
        qpos = rotate_world(qpos, Y_UP_TO_Z_UP)
    info = {"source_up": source_up, "how": how}
    if evidence is not None:
        info["evidence"] = evidence
    if source_up == "y":
        info["conversion"] = "rotated +90 deg about x (source y -> z, z -> -y)"
    return qpos, info
