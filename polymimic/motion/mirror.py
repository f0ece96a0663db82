"""Left-right mirrored motion: the reflection of a clip across the humanoid's sagittal plane
(world y -> -y; MuJoCo's x is forward, y left), a data augmentation: the mirror of a walk that
turns left is a walk that turns right, and the mirror of a valid clip is a valid clip.

The humanoid's body frames are parallel to the world at rest (polymimic.humanoid), so the
reflection of a pose is exact on the rotations. With M = diag(1, -1, 1), M Rx(a) M = Rx(-a),
M Ry(b) M = Ry(b) and M Rz(c) M = Rz(-c): every hinge triple (x, y, z) of a body goes to its
mirror body (L_ <-> R_) with its x and z angles negated, and the root quaternion (w, x, y, z)
becomes (w, -x, y, -z). The same map turns a PD target (an action) into the mirrored one.

The SMPL neutral skeleton is only nearly symmetric (L_Hip sits 6.95 cm left of the pelvis,
R_Hip 6.77 cm right), so the mirrored clip's body positions are our skeleton's in the mirrored
pose, within a few centimetres of the reflected positions: the clip is rebuilt from its qpos by
forward kinematics (:func:`~polymimic.motion.clip.clip_from_qpos`) and set on the floor again.
"""

from __future__ import annotations

import numpy as np

from polymimic import humanoid
from polymimic.motion.clip import Clip, clip_from_qpos


def _mirror_name(body: str) -> str:
    for a, b in (("L_", "R_"), ("R_", "L_")):
        if body.startswith(a):
            return b + body[len(a) :]
    return body


# body i of the mirrored pose takes the pose of body MIRROR_BODY[i]
MIRROR_BODY: tuple[int, ...] = tuple(
    humanoid.BODY_INDEX[_mirror_name(n)] for n in humanoid.BODY_NAMES
)
# hinge k of the mirrored pose is HINGE_SIGN[k] * hinge HINGE_SOURCE[k] of the pose
HINGE_SOURCE = np.array(
    [humanoid.JOINT_NAMES.index(f"{_mirror_name(j[:-2])}{j[-2:]}") for j in humanoid.JOINT_NAMES]
)
HINGE_SIGN = np.array([-1.0 if j.endswith(("_x", "_z")) else 1.0 for j in humanoid.JOINT_NAMES])


def mirror_hinges(hinges: np.ndarray) -> np.ndarray:
    """(..., 69) hinge angles (or PD targets, or hinge velocities) of the mirrored pose."""
    return HINGE_SIGN * np.asarray(hinges)[..., HINGE_SOURCE]


def mirror_qpos(qpos: np.ndarray) -> np.ndarray:
    """(..., 76) qpos (root position, root quaternion wxyz, 69 hinges) reflected across the
    world xz-plane. Its own inverse."""
    qpos = np.asarray(qpos, dtype=np.float64)
    out = np.empty_like(qpos)
    out[..., 0:3] = qpos[..., 0:3] * (1.0, -1.0, 1.0)
    out[..., 3:7] = qpos[..., 3:7] * (1.0, -1.0, 1.0, -1.0)
    out[..., 7:] = mirror_hinges(qpos[..., 7:])
    return out


def mirror_clip(clip: Clip, name: str | None = None) -> Clip:
    """The left-right mirror of ``clip`` (named ``name``, default ``<name>_mirrored``), rebuilt
    from its mirrored qpos at the same frame rate and set on the floor."""
    meta = {**clip.meta, "mirrored_from": clip.name}
    return clip_from_qpos(
        name or f"{clip.name}_mirrored", mirror_qpos(clip.qpos), clip.fps, clip.source, meta
    )
