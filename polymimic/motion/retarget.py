"""Retarget the ACCAD (Female1) BVH skeleton onto the SMPL humanoid of :mod:`polymimic.humanoid`.

Method (all frames of a clip at once):

1. **Level the source** (:func:`fit_floor`). ACCAD's capture floor is tilted by about 0.9 %
   in the file's frame, so stance heights drift by several cm over a long walk. A plane is
   fitted under the slow foot points and the whole source is rotated (about 0.5 degrees) to
   make it level.
2. **Scale the source** (:func:`scale_source`, also used by :mod:`polymimic.motion.quality`).
   Positions are multiplied by ``s`` about the world origin, then shifted vertically by ``dz``.
   ``s`` is the ratio of rest-pose vertical extents from the ankle joints to the head joint
   (SMPL 1.444 m, ACCAD 1.468 m: s = 0.984). ACCAD's foot joints sit about 5 cm higher above
   its floor than SMPL's do (ankle 12 cm vs 7 cm), so the scaled skeleton would float; ``dz``
   is the median shift that puts the SMPL feet (with the source's foot orientation) on the
   floor on the frames where the source feet are planted (about -4 cm). Points still below the
   floor (ACCAD's hands when lying down) are lifted to z = 0.
3. **Rotation copy** (:func:`rotation_copy`). Both skeletons have world-aligned joint frames in
   a T-pose with the same axes, so each SMPL body takes the world rotation of its ACCAD joint
   (:data:`ROTATION_MAP`); local rotations become intrinsic x-y-z hinge angles, chosen
   continuous over time. This is the initial guess and the regulariser.
4. **Batched fit** (:func:`fit`): Levenberg-Marquardt over every frame at once, with analytic
   Jacobians of our own FK (:class:`TorchFK`, equal to MuJoCo's), minimising the weighted sum of
   (:class:`FitWeights`): keypoint distances to the scaled source (feet, wrists, hands, head
   strongly; pelvis, knees, elbows, hips, shoulders, neck weakly: the bone lengths differ),
   world-rotation distance to the copy (weakly; it fixes the twists positions cannot see), a
   small pull of hinge angles towards the copy (stronger for fingers and toes), second
   differences over time (smoothness), hinge ranges, any geometry below the floor, and **foot
   planting**: on frames where a source foot point (ankle or toe) is planted (within
   PLANT_HEIGHT of its lowest height and slower than PLANT_SPEED, :func:`planted_mask`), the
   matching SMPL body's lowest geometry point is held on the floor and its horizontal position
   at one constant per contact phase (:func:`contact_pins`).

The result is a (T, 76) qpos; :func:`polymimic.motion.clip.clip_from_qpos` turns it into a clip.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from polymimic import humanoid
from polymimic.errors import UserError
from polymimic.motion.npz import one_line
from polymimic.rotations import (
    axis_angle_to_matrix,
    continuous_euler_xyz,
    euler_xyz_to_matrix,
    matrix_to_euler_xyz,
    matrix_to_quat,
    skew,
)

METHOD = (
    "polymimic retarget v1: levelled, scaled source; rotation copy; batched Levenberg-Marquardt "
    "keypoint fit with foot planting"
)

PLANT_HEIGHT = 0.02  # m above the foot point's lowest height in the clip
PLANT_SPEED = 0.20  # m/s
FLOOR_RIDGE = 0.01  # m^2: see fit_floor
MAX_FLOOR_SLOPE = 0.05  # a fitted floor steeper than this is not trusted (left unlevelled)

# SMPL body -> ACCAD joint whose world rotation it copies.
ROTATION_MAP: dict[str, str] = {
    "Pelvis": "Hips",
    "L_Hip": "LeftUpLeg", "L_Knee": "LeftLeg", "L_Ankle": "LeftFoot", "L_Toe": "LeftToeBase",
    "R_Hip": "RightUpLeg", "R_Knee": "RightLeg", "R_Ankle": "RightFoot", "R_Toe": "RightToeBase",
    "Torso": "ToSpine", "Spine": "Spine", "Chest": "Spine1", "Neck": "Neck", "Head": "Head",
    "L_Thorax": "LeftShoulder", "L_Shoulder": "LeftArm", "L_Elbow": "LeftForeArm",
    "L_Wrist": "LeftHand", "L_Hand": "LeftHand",
    "R_Thorax": "RightShoulder", "R_Shoulder": "RightArm", "R_Elbow": "RightForeArm",
    "R_Wrist": "RightHand", "R_Hand": "RightHand",
}  # fmt: skip

# SMPL body -> ACCAD joint (or End Site) whose position it should reach, and the weight.
KEYPOINT_MAP: dict[str, tuple[str, float]] = {
    "Pelvis": ("Hips", 0.5),
    "L_Hip": ("LeftUpLeg", 0.2), "R_Hip": ("RightUpLeg", 0.2),
    "L_Knee": ("LeftLeg", 0.3), "R_Knee": ("RightLeg", 0.3),
    "L_Ankle": ("LeftFoot", 1.0), "R_Ankle": ("RightFoot", 1.0),
    "L_Toe": ("LeftToeBase", 1.0), "R_Toe": ("RightToeBase", 1.0),
    "Neck": ("Neck", 0.3), "Head": ("Head", 1.0),
    "L_Shoulder": ("LeftArm", 0.2), "R_Shoulder": ("RightArm", 0.2),
    "L_Elbow": ("LeftForeArm", 0.3), "R_Elbow": ("RightForeArm", 0.3),
    "L_Wrist": ("LeftHand", 1.0), "R_Wrist": ("RightHand", 1.0),
    "L_Hand": ("LeftHand_End", 1.0), "R_Hand": ("RightHand_End", 1.0),
}  # fmt: skip

# Weight of each body's world-rotation term (times FitWeights.rotation).
ROT_BODY_WEIGHT: dict[str, float] = {
    "Pelvis": 1.0, "Torso": 0.5, "Spine": 0.5, "Chest": 0.5, "Neck": 0.3, "Head": 1.0,
    "L_Ankle": 1.0, "R_Ankle": 1.0, "L_Toe": 0.3, "R_Toe": 0.3,
    "L_Wrist": 0.1, "R_Wrist": 0.1, "L_Hand": 0.1, "R_Hand": 0.1,
}  # fmt: skip
DEFAULT_ROT_BODY_WEIGHT = 0.2
HAND_FLOOR_FADE = (0.02, 0.08)  # m: hand rotation target off below, fully on above

# Weight of each body's pull of its hinge angles towards the rotation copy (times
# FitWeights.prior).
# The finger boxes (L_Hand/R_Hand) and toes are what the fit would otherwise fold away from the
# floor; the source has no finger or toe detail worth keeping anyway.
PRIOR_BODY_WEIGHT: dict[str, float] = {
    "L_Hand": 50.0, "R_Hand": 50.0, "L_Toe": 10.0, "R_Toe": 10.0,
}  # fmt: skip
DEFAULT_PRIOR_BODY_WEIGHT = 1.0

# Extra smoothness of some bodies' hinge angles (times FitWeights.smooth_hinge). Hip flexion is
# the middle (y) angle of the x-y-z hinge triple, so crouching and lying put the hips near
# gimbal lock, where small rotations need large, fast changes of the x and z hinges.
SMOOTH_BODY_WEIGHT: dict[str, float] = {"L_Hip": 3.0, "R_Hip": 3.0}

# The source foot points tested for planting, paired with the SMPL bodies that get pinned.
FOOT_POINTS: tuple[tuple[str, str], ...] = (
    ("L_Ankle", "LeftFoot"), ("L_Toe", "LeftToeBase"),
    ("R_Ankle", "RightFoot"), ("R_Toe", "RightToeBase"),
)  # fmt: skip
assert tuple(b for b, _ in FOOT_POINTS) == humanoid.FOOT_BODIES


@dataclass
class FitWeights:
    keypoint: float = 1.0
    rotation: float = 0.01
    plant_height: float = 20.0
    plant_xy: float = 100.0
    floor: float = 200.0
    smooth_hinge: float = 0.3
    smooth_root_pos: float = 1.0
    smooth_root_rot: float = 0.05
    limit: float = 10.0
    prior: float = 0.0002
    iterations: int = 60
    tolerance: float = 1e-4  # stop when a step lowers the cost by less than this fraction


@dataclass
class ScaledSource:
    """The source prepared for retargeting: levelled, and scaled to SMPL size."""

    names: list[str]  # source joint names
    level_pos: np.ndarray  # (T, J, 3) levelled source joint positions [m], MuJoCo frame
    level_rot: np.ndarray  # (T, J, 3, 3) levelled source joint world rotations
    positions: np.ndarray  # (T, J, 3) levelled and scaled to SMPL size
    scale: float
    dz: float  # vertical shift after scaling [m]
    tilt: np.ndarray  # (3, 3) rotation applied to level the source floor
    floor_slope: tuple[float, float]  # fitted source floor gradient dz/dx, dz/dy
    planted: np.ndarray  # (T, 4) bool, FOOT_POINTS order, from the levelled unscaled source
    fps: float

    def joint(self, name: str) -> np.ndarray:
        return self.positions[:, self.names.index(name)]


@dataclass
class RetargetResult:
    qpos: np.ndarray  # (T, 76)
    meta: dict
    scaled: ScaledSource


# --------------------------------------------------------------------------------------------
# Differentiable FK of our humanoid


class TorchFK:
    """Forward kinematics of the humanoid in torch; agrees with ``mj_kinematics``.

    ``__call__(root_pos (T,3), root_rot (T,3,3), hinge (T,69))`` gives body origins (T,24,3)
    and world rotations (T,24,3,3) in MJCF body order. :meth:`lowest_z` gives the lowest
    world z of each body's geom (T,24), as :func:`humanoid.geom_lowest_z` does.
    """

    def __init__(self, model: mujoco.MjModel | None = None, dtype=torch.float64):
        model = model or humanoid.load_model()
        nb = humanoid.NUM_BODIES
        if not np.allclose(model.body_quat[1 : nb + 1], [1, 0, 0, 0]):
            raise RuntimeError("TorchFK assumes identity body frames at rest")
        self.dtype = dtype
        self.offsets = torch.tensor(model.body_pos[1 : nb + 1], dtype=dtype)
        self.parents = humanoid.PARENTS
        gids = humanoid.humanoid_geom_ids(model)
        if not np.array_equal(model.geom_bodyid[gids], np.arange(1, nb + 1)):
            raise RuntimeError("TorchFK assumes one geom per body, in body order")
        gmat = np.zeros((nb, 9))
        for i, g in enumerate(gids):
            mujoco.mju_quat2Mat(gmat[i], model.geom_quat[g])
        self.geom_pos = torch.tensor(model.geom_pos[gids], dtype=dtype)
        self.geom_mat = torch.tensor(gmat.reshape(nb, 3, 3), dtype=dtype)
        size = model.geom_size[gids]
        gtype = model.geom_type[gids]
        box = gtype == mujoco.mjtGeom.mjGEOM_BOX
        cap = gtype == mujoco.mjtGeom.mjGEOM_CAPSULE
        if not np.all(box | cap):
            raise RuntimeError("TorchFK handles box and capsule geoms only")
        # lowest z = centre z - sum_j |R_world[2, j]| * half[j] - radius
        half = np.where(box[:, None], size, 0.0)
        half[cap, 2] = size[cap, 1]
        self.geom_half = torch.tensor(half, dtype=dtype)
        self.geom_radius = torch.tensor(np.where(cap, size[:, 0], 0.0), dtype=dtype)

    def __call__(self, root_pos, root_rot, hinge):
        T = hinge.shape[0]
        local = euler_xyz_to_matrix(hinge.reshape(T, humanoid.NUM_BODIES - 1, 3))
        pos = [root_pos]
        rot = [root_rot]
        for b in range(1, humanoid.NUM_BODIES):
            p = self.parents[b]
            pos.append(pos[p] + torch.einsum("tij,j->ti", rot[p], self.offsets[b]))
            rot.append(rot[p] @ local[:, b - 1])
        return torch.stack(pos, 1), torch.stack(rot, 1)

    def geoms(self, pos, rot):
        """World geom centres (T,24,3) and rotations (T,24,3,3)."""
        gpos = pos + torch.einsum("tbij,bj->tbi", rot, self.geom_pos)
        return gpos, rot @ self.geom_mat

    def lowest_z(self, pos, rot):
        gpos, grot = self.geoms(pos, rot)
        return gpos[..., 2] - (grot[..., 2, :].abs() * self.geom_half).sum(-1) - self.geom_radius


# --------------------------------------------------------------------------------------------
# Source preparation


def _check_skeleton(motion) -> None:
    needed = set(ROTATION_MAP.values()) | {j for j, _ in KEYPOINT_MAP.values()}
    missing = sorted(needed - set(motion.names))
    if missing:
        raise UserError(
            f"{motion.path}: not the ACCAD skeleton this importer retargets; "
            f"missing joints: {', '.join(missing)}"
        )


def _rest_positions(motion) -> np.ndarray:
    pos = np.zeros((len(motion.names), 3))
    for j, p in enumerate(motion.parents):
        if p >= 0:
            pos[j] = pos[p] + motion.offsets[j]
    return pos


def _smpl_rest_positions() -> np.ndarray:
    pos = np.zeros((humanoid.NUM_BODIES, 3))
    for b, p in enumerate(humanoid.PARENTS):
        if p >= 0:
            pos[b] = pos[p] + humanoid.smpl_to_mujoco(humanoid.BODIES[b].offset_smpl)
    return pos


def source_scale(motion) -> float:
    """Ratio of rest-pose vertical extents, ankle joints (mean of L/R) to head joint."""
    src = _rest_positions(motion)
    smpl = _smpl_rest_positions()
    bi = humanoid.BODY_INDEX
    smpl_ext = smpl[bi["Head"], 2] - 0.5 * (smpl[bi["L_Ankle"], 2] + smpl[bi["R_Ankle"], 2])
    si = motion.names.index
    src_ext = src[si("Head"), 2] - 0.5 * (src[si("LeftFoot"), 2] + src[si("RightFoot"), 2])
    if not src_ext > 0.1:
        raise UserError(f"{motion.path}: the rest pose does not stand upright (head below feet)")
    return float(smpl_ext / src_ext)


def planted_mask(points: np.ndarray, fps: float) -> np.ndarray:
    """(T, K, 3) foot point positions [m] -> (T, K) bool planted.

    Planted: within PLANT_HEIGHT of the point's lowest height in the clip and moving slower
    than PLANT_SPEED (3-D speed, central differences).
    """
    z = points[..., 2]
    near = z <= z.min(axis=0, keepdims=True) + PLANT_HEIGHT
    vel = np.gradient(points, 1.0 / fps, axis=0)
    slow = np.linalg.norm(vel, axis=-1) < PLANT_SPEED
    return near & slow


def _copied_rotations(src_rot: np.ndarray, names: list[str]) -> np.ndarray:
    """(T, 24, 3, 3) world rotations for the SMPL bodies copied from the source."""
    idx = [names.index(ROTATION_MAP[b]) for b in humanoid.BODY_NAMES]
    return src_rot[:, idx]


def _foot_drop(fk: TorchFK, rot: np.ndarray) -> np.ndarray:
    """Height of each SMPL body origin above its lowest geom point, for given rotations."""
    r = torch.tensor(rot, dtype=fk.dtype)
    zero = torch.zeros(*rot.shape[:2], 3, dtype=fk.dtype)
    return (-fk.lowest_z(zero, r)).numpy()


def fit_floor(points: np.ndarray, fps: float) -> tuple[float, float]:
    """Gradient (dz/dx, dz/dy) of the floor under a source's slow foot points.

    ACCAD's capture floor is not level in the file's frame (about 0.9 % of slope, the same
    gradient in every take), so on long walks stance heights drift by several cm. We fit
    ``z = gx x + gy y + c_k`` (one intercept per foot point k) to the foot points moving slower
    than PLANT_SPEED, dropping points more than 1.5 cm above the fit (a slow foot in the air)
    and refitting, with a ridge penalty that keeps the gradient near 0 unless the feet travel:
    a clip standing in place cannot tell a slope from its posture.
    """
    T, K, _ = points.shape
    speed = np.linalg.norm(np.gradient(points, 1.0 / fps, axis=0), axis=-1)
    rows, z = [], []
    for k in range(K):
        sel = speed[:, k] < PLANT_SPEED
        onehot = np.zeros((sel.sum(), K))
        onehot[:, k] = 1.0
        rows.append(np.concatenate([points[sel, k, :2], onehot], axis=1))
        z.append(points[sel, k, 2])
    A, z = np.concatenate(rows), np.concatenate(z)
    if len(z) < 10:
        return 0.0, 0.0
    A[:, :2] -= A[:, :2].mean(axis=0)
    keep = np.ones(len(z), dtype=bool)
    ridge = np.diag([FLOOR_RIDGE, FLOOR_RIDGE] + [1e-9] * K)  # a point never slow: intercept 0
    coef = np.zeros(2 + K)
    for _ in range(5):
        Ak, zk = A[keep], z[keep]
        if len(zk) < 10:
            break
        coef = np.linalg.solve(Ak.T @ Ak / len(zk) + ridge, Ak.T @ zk / len(zk))
        keep = z - A @ coef < 0.015
    gx, gy = float(coef[0]), float(coef[1])
    if np.hypot(gx, gy) > MAX_FLOOR_SLOPE:
        return 0.0, 0.0
    return gx, gy


def level_rotation(gx: float, gy: float) -> np.ndarray:
    """The rotation that turns the floor normal (-gx, -gy, 1) to +z (about a horizontal axis)."""
    n = np.array([-gx, -gy, 1.0])
    n /= np.linalg.norm(n)
    axis = np.cross(n, [0.0, 0.0, 1.0])
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.eye(3)
    K = skew(axis / s)
    c = n[2]
    return np.eye(3) + s * K + (1 - c) * K @ K


def scale_source(motion, fk: TorchFK | None = None) -> ScaledSource:
    """Level, then scale the source skeleton's joint positions to SMPL size (module docstring).

    This is the one definition of "the source scaled to SMPL size" that both the retargeting
    and :mod:`polymimic.motion.quality` use.
    """
    _check_skeleton(motion)
    fk = fk or TorchFK()
    raw_pos, raw_rot = motion.fk()
    feet = [motion.names.index(j) for _, j in FOOT_POINTS]
    gx, gy = fit_floor(raw_pos[:, feet], motion.fps)
    tilt = level_rotation(gx, gy)
    src_pos = raw_pos @ tilt.T
    src_rot = tilt @ raw_rot
    s = source_scale(motion)
    planted = planted_mask(src_pos[:, feet], motion.fps)
    drop = _foot_drop(fk, _copied_rotations(src_rot, motion.names))
    body = [humanoid.BODY_INDEX[b] for b, _ in FOOT_POINTS]
    # joint height that puts the body's geometry on the floor, minus the scaled source height
    need = drop[:, body] - s * src_pos[:, feet, 2]
    dz = float(np.median(need[planted])) if planted.any() else float(need.max())
    scaled = src_pos * s
    # Lying down, ACCAD's hands dip up to 8 cm into its floor (SOURCES.md section 3); a point
    # below the floor is no target for a body that must stay above it, so lift it to z = 0.
    scaled[..., 2] = np.maximum(scaled[..., 2] + dz, 0.0)
    return ScaledSource(
        names=list(motion.names),
        level_pos=src_pos,
        level_rot=src_rot,
        positions=scaled,
        scale=s,
        dz=dz,
        tilt=tilt,
        floor_slope=(gx, gy),
        planted=planted,
        fps=motion.fps,
    )


# --------------------------------------------------------------------------------------------
# Rotation copy -> hinge angles


def rotation_copy(src_rot: np.ndarray, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Root rotation (T,3,3) and hinge angles (T,69) copying the source's world rotations."""
    glob = _copied_rotations(src_rot, names)
    hinge = np.zeros((len(src_rot), humanoid.NUM_DOF))
    for b in range(1, humanoid.NUM_BODIES):
        p = humanoid.PARENTS[b]
        local = np.swapaxes(glob[:, p], -1, -2) @ glob[:, b]
        hinge[:, 3 * (b - 1) : 3 * b] = continuous_euler_xyz(matrix_to_euler_xyz(local))
    return glob[:, 0], hinge


# --------------------------------------------------------------------------------------------
# The fit


def _phases(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous True runs of a (T,) mask as [start, end) pairs."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def contact_pins(scaled: ScaledSource) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal pin targets (T, 4, 2) for the foot bodies and where they apply (T, 4).

    On a contact phase (a run of planted frames) the target is the phase's mean scaled source
    position. The frame just before and just after a phase get the pin plus the source's own
    displacement from the phase's first/last frame, so the foot arrives at and leaves its pin
    the way the source foot does (otherwise a one- or two-frame contact of a run would be
    reached by a jump).
    """
    T = len(scaled.planted)
    pin = np.zeros((T, len(FOOT_POINTS), 2))
    mask = np.zeros((T, len(FOOT_POINTS)))
    for k, (_, joint) in enumerate(FOOT_POINTS):
        xy = scaled.joint(joint)[:, :2]
        planted = scaled.planted[:, k]
        for a, b in _phases(planted):
            centre = xy[a:b].mean(axis=0)
            pin[a:b, k] = centre
            mask[a:b, k] = 1.0
            if a > 0 and not planted[a - 1]:
                pin[a - 1, k] = centre + xy[a - 1] - xy[a]
                mask[a - 1, k] = 1.0
            if b < T and not planted[b]:
                pin[b, k] = centre + xy[b] - xy[b - 1]
                mask[b, k] = 1.0
    return pin, mask


NV_FIT = 6 + humanoid.NUM_DOF  # per-frame unknowns: root position, root rotation step, hinges


class _Problem:
    """Per-frame weighted residuals r_t and their analytic Jacobians; smoothness across frames.

    The unknowns of frame t are v_t = (root position, root rotation correction, 69 hinges).
    The root rotation is carried as a matrix ``root_rot``; a step dv turns it into
    ``root_rot @ exp(dv[3:6])`` and adds dv[3:6] to v[3:6], the accumulated correction that the
    smoothness term sees.
    """

    def __init__(self, scaled, hinge0, glob_rot, fk: TorchFK, w: FitWeights):
        dt = fk.dtype
        T = len(glob_rot)
        bi = humanoid.BODY_INDEX
        self.fk, self.T, self.dtype = fk, T, dt
        self.kp_body = [bi[b] for b in KEYPOINT_MAP]
        self.kp_tgt = torch.tensor(
            np.stack([scaled.joint(j) for j, _ in KEYPOINT_MAP.values()], 1), dtype=dt
        )
        kp_w = np.array([wt for _, wt in KEYPOINT_MAP.values()]) * w.keypoint
        self.kp_sw = torch.tensor(np.sqrt(kp_w), dtype=dt)[:, None]
        self.rot_tgt = torch.tensor(glob_rot, dtype=dt)
        rot_w = np.array(
            [ROT_BODY_WEIGHT.get(b, DEFAULT_ROT_BODY_WEIGHT) for b in humanoid.BODY_NAMES]
        )
        rot_w = np.broadcast_to(rot_w * w.rotation, (T, len(rot_w))).copy()
        # A source hand at the floor has an unreliable orientation (ACCAD's hands then point
        # into the floor): fade its rotation target out so the SMPL hand can lie flat.
        for side, end in (("L", "LeftHand_End"), ("R", "RightHand_End")):
            z = scaled.scale * scaled.level_pos[:, scaled.names.index(end), 2] + scaled.dz
            lo, hi = HAND_FLOOR_FADE
            fade = np.clip((z - lo) / (hi - lo), 0.0, 1.0)
            for b in (f"{side}_Wrist", f"{side}_Hand"):
                rot_w[:, bi[b]] *= fade
        self.rot_sw = torch.tensor(np.sqrt(rot_w), dtype=dt)[..., None, None]
        self.foot_body = [bi[b] for b, _ in FOOT_POINTS]
        planted = scaled.planted.astype(np.float64)
        self.ph_sw = torch.tensor(planted * np.sqrt(w.plant_height), dtype=dt)
        pin, xy_mask = contact_pins(scaled)
        self.pxy_sw = torch.tensor(xy_mask * np.sqrt(w.plant_xy), dtype=dt)[..., None]
        self.pin = torch.tensor(pin, dtype=dt)
        self.floor_sw = float(np.sqrt(w.floor))
        lim = np.repeat([np.radians(b.hinge_range_deg) for b in humanoid.BODIES[1:]], 3)
        self.lim = torch.tensor(lim - np.radians(5.0), dtype=dt)
        self.limit_sw = float(np.sqrt(w.limit))
        prior = np.repeat(
            [PRIOR_BODY_WEIGHT.get(b, DEFAULT_PRIOR_BODY_WEIGHT) for b in humanoid.BODY_NAMES[1:]],
            3,
        )
        self.prior_w = torch.tensor(prior * w.prior, dtype=dt)
        self.hinge0 = torch.tensor(hinge0, dtype=dt)
        smooth = np.concatenate(
            [
                np.full(3, w.smooth_root_pos),
                np.full(3, w.smooth_root_rot),
                w.smooth_hinge
                * np.repeat([SMOOTH_BODY_WEIGHT.get(b, 1.0) for b in humanoid.BODY_NAMES[1:]], 3),
            ]
        )
        self.smooth_w = torch.tensor(smooth, dtype=dt)
        # rotational unknowns: 3 root axes pivoting at the root, then 3 hinges per body
        nb = humanoid.NUM_BODIES
        self.pivot = [0, 0, 0] + [b for b in range(1, nb) for _ in range(3)]
        sub = np.eye(nb, dtype=bool)
        for b in range(nb - 1, 0, -1):
            sub[humanoid.PARENTS[b]] |= sub[b]
        self.subtree = torch.tensor(sub[self.pivot], dtype=dt)  # (72, 24)
        self.rot_ws = self.subtree * torch.tensor(rot_w, dtype=dt)[:, None]  # (T, 72, 24)
        self.rot_sws = self.rot_ws @ self.subtree.T  # (T, 72, 72): sum_b w_tb S_ib S_jb

    def residuals(self, v, root_rot, with_jacobian: bool = False):
        fk, T = self.fk, v.shape[0]
        root_pos, hinge = v[:, :3], v[:, 6:]
        pos, rot = fk(root_pos, root_rot, hinge)
        gpos, grot = fk.geoms(pos, rot)
        low = gpos[..., 2] - (grot[..., 2, :].abs() * fk.geom_half).sum(-1) - fk.geom_radius
        fb = self.foot_body
        res = {
            "keypoint": ((pos[:, self.kp_body] - self.kp_tgt) * self.kp_sw).reshape(T, -1),
            "rotation": ((rot - self.rot_tgt) * self.rot_sw).reshape(T, -1),
            "plant_height": low[:, fb] * self.ph_sw,
            "plant_xy": ((pos[:, fb, :2] - self.pin) * self.pxy_sw).reshape(T, -1),
            "floor": torch.relu(-low) * self.floor_sw,
            "limit": torch.relu(hinge.abs() - self.lim) * self.limit_sw,
            "prior": (hinge - self.hinge0) * self.prior_w.sqrt(),
        }
        if not with_jacobian:
            return res
        # world axes of the rotational unknowns
        nh = humanoid.NUM_BODIES - 1
        rp = rot[:, list(humanoid.PARENTS[1:])]  # (T, 23, 3, 3)
        alpha = hinge.reshape(T, nh, 3)[..., 0]
        rx_ey = torch.stack([torch.zeros_like(alpha), torch.cos(alpha), torch.sin(alpha)], -1)
        u_a = rp[..., :, 0]
        u_b = torch.einsum("tbij,tbj->tbi", rp, rx_ey)
        u_c = rot[:, 1:, :, 2]
        U = torch.cat(
            [root_rot.transpose(1, 2), torch.stack([u_a, u_b, u_c], 2).reshape(T, 3 * nh, 3)], 1
        )  # (T, 72, 3)
        P = pos[:, self.pivot]  # (T, 72, 3)
        S = self.subtree[None, :, :, None]  # (1, 72, 24, 1)
        Ue = U[:, :, None, :].expand(T, U.shape[1], humanoid.NUM_BODIES, 3)
        dpos = S * torch.cross(Ue, pos[:, None] - P[:, :, None], dim=-1)  # (T, 72, 24, 3)
        dgpos_z = S[..., 0] * torch.cross(Ue, gpos[:, None] - P[:, :, None], dim=-1)[..., 2]
        G = grot[:, None]  # (T, 1, 24, 3, 3)
        dg_row2 = U[:, :, None, None, 0] * G[..., 1, :] - U[:, :, None, None, 1] * G[..., 0, :]
        dlow = dgpos_z - (torch.sign(G[..., 2, :]) * dg_row2 * fk.geom_half).sum(-1) * S[..., 0]
        eye = torch.eye(3, dtype=self.dtype)

        def pos_jac(bodies, dims=3):
            k = len(bodies)
            jp = eye[:dims].expand(T, k, dims, 3)
            jr = dpos[:, :, bodies, :dims].permute(0, 2, 3, 1)
            return torch.cat([jp, jr], -1)  # (T, k, dims, 75)

        def low_jac(bodies):
            k = len(bodies)
            jp = torch.zeros(T, k, 3, dtype=self.dtype)
            jp[..., 2] = 1.0
            return torch.cat([jp, dlow[:, :, bodies].permute(0, 2, 1)], -1)  # (T, k, 75)

        # Residuals other than rotation and limit: an explicit Jacobian (T, R, 75).
        jac = {
            "keypoint": (pos_jac(self.kp_body) * self.kp_sw[..., None]).reshape(T, -1, NV_FIT),
            "plant_height": low_jac(fb) * self.ph_sw[..., None],
            "plant_xy": (pos_jac(fb, 2) * self.pxy_sw[..., None]).reshape(T, -1, NV_FIT),
            "floor": -low_jac(list(range(humanoid.NUM_BODIES)))
            * ((low < 0) * self.floor_sw)[..., None],
        }
        J = torch.cat(list(jac.values()), 1)
        r = torch.cat([res[k] for k in jac], -1)
        Jt = J.transpose(1, 2)
        H = Jt @ J
        g = (Jt @ r[..., None])[..., 0]
        # Rotation term in closed form: d(R_b)/d(theta_i) = [u_i]x R_b, so with orthonormal R_b
        # <[u_i]x R_b, [u_j]x R_b> = 2 u_i.u_j and <[u_i]x R_b, R_b - G_b> = -u_i . ax(G_b R_b^T).
        n = self.rot_tgt @ rot.transpose(-1, -2)
        ax = torch.stack(
            [n[..., 2, 1] - n[..., 1, 2], n[..., 0, 2] - n[..., 2, 0], n[..., 1, 0] - n[..., 0, 1]],
            -1,
        )  # (T, 24, 3)
        H[:, 3:, 3:] += 2 * (U @ U.transpose(1, 2)) * self.rot_sws
        g[:, 3:] -= (U * torch.einsum("tib,tbk->tik", self.rot_ws, ax)).sum(-1)
        # hinge limits: diagonal
        active = (hinge.abs() > self.lim) * torch.sign(hinge) * self.limit_sw
        idx = 6 + torch.arange(humanoid.NUM_DOF)
        H[:, idx, idx] += active**2
        g[:, 6:] += active * res["limit"]
        H[:, idx, idx] += self.prior_w
        g[:, 6:] += self.prior_w * (hinge - self.hinge0)
        return res, H, g

    def smooth_apply(self, x: torch.Tensor) -> torch.Tensor:
        """S x for S = D2^T W D2 (second differences over time, per unknown)."""
        if len(x) < 3:
            return torch.zeros_like(x)
        d = (x[2:] - 2 * x[1:-1] + x[:-2]) * self.smooth_w
        out = torch.zeros_like(x)
        out[2:] += d
        out[1:-1] -= 2 * d
        out[:-2] += d
        return out

    def smooth_diag(self) -> torch.Tensor:
        T = self.T
        c = torch.zeros(T, dtype=self.dtype)
        if T >= 3:
            for off, k in ((0, 1.0), (1, 4.0), (2, 1.0)):
                c[off : T - 2 + off] += k
        return c[:, None] * self.smooth_w

    def cost_terms(self, v, root_rot) -> dict[str, float]:
        out = {k: float((r**2).sum()) for k, r in self.residuals(v, root_rot).items()}
        out["smooth"] = float((v * self.smooth_apply(v)).sum())
        return out


def _pcg(apply_A, b, precond, iters: int = 100, rtol: float = 1e-4):
    x = torch.zeros_like(b)
    r = b.clone()
    z = precond(r)
    p = z.clone()
    rz = (r * z).sum()
    b_norm = float(b.norm()) or 1.0
    for _ in range(iters):
        Ap = apply_A(p)
        alpha = rz / (p * Ap).sum()
        x += alpha * p
        r -= alpha * Ap
        if float(r.norm()) < rtol * b_norm:
            break
        z = precond(r)
        rz_new = (r * z).sum()
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x


def fit(
    scaled: ScaledSource,
    root_rot0: np.ndarray,
    hinge0: np.ndarray,
    glob_rot: np.ndarray,
    fk: TorchFK,
    weights: FitWeights | None = None,
) -> tuple[np.ndarray, dict]:
    """Levenberg-Marquardt over all frames at once.

    Each step solves (J^T J + S + lambda D) dv = -(J^T r + S v), where J^T J is block-diagonal
    (one 75x75 block per frame) and S is the second-difference smoothness coupling frames; the
    system is solved by conjugate gradients preconditioned with the per-frame blocks.
    """
    threads = torch.get_num_threads()
    # Hundreds of small batched ops: one thread is several times faster than two or more, and
    # much faster still on a machine shared with other jobs.
    torch.set_num_threads(1)
    try:
        return _fit(scaled, root_rot0, hinge0, glob_rot, fk, weights or FitWeights())
    finally:
        torch.set_num_threads(threads)


def _fit(scaled, root_rot0, hinge0, glob_rot, fk, w: FitWeights) -> tuple[np.ndarray, dict]:
    prob = _Problem(scaled, hinge0, glob_rot, fk, w)
    T = prob.T
    v = torch.zeros(T, NV_FIT, dtype=prob.dtype)
    v[:, :3] = torch.tensor(scaled.joint(KEYPOINT_MAP["Pelvis"][0]))
    v[:, 6:] = torch.tensor(hinge0)
    root_rot = torch.tensor(root_rot0, dtype=prob.dtype)
    t0 = time.perf_counter()
    start = prob.cost_terms(v, root_rot)
    cost = sum(start.values())
    lam, nu = 1e-2, 2.0
    sdiag = prob.smooth_diag()
    steps = rejected = 0
    for _ in range(w.iterations):
        _, H, g = prob.residuals(v, root_rot, with_jacobian=True)
        g = g + prob.smooth_apply(v)
        hdiag = torch.diagonal(H, dim1=1, dim2=2) + sdiag
        done = False
        while True:
            damp = lam * (hdiag + 1e-6)
            # block-Jacobi preconditioner: the inverse of each frame's own block
            Minv = torch.cholesky_inverse(torch.linalg.cholesky(H + torch.diag_embed(sdiag + damp)))

            def precond(x, Minv=Minv):
                return (Minv @ x[..., None])[..., 0]

            def apply_A(x, damp=damp, H=H):
                return (H @ x[..., None])[..., 0] + prob.smooth_apply(x) + damp * x

            dv = _pcg(apply_A, -g, precond)
            new_v = v + dv
            new_rot = root_rot @ axis_angle_to_matrix(dv[:, 3:6])
            new_cost = sum(prob.cost_terms(new_v, new_rot).values())
            # gain ratio against the (undamped) quadratic model (Nielsen's damping update)
            predicted = -float((g * dv).sum() + 0.5 * (dv * (apply_A(dv) - damp * dv)).sum())
            rho = (cost - new_cost) / max(predicted, 1e-300)
            if new_cost < cost and rho > 0:
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                break
            rejected += 1
            lam *= nu
            nu *= 2.0
            if lam > 1e8:
                done = True
                break
        if done:
            break
        steps += 1
        rel = (cost - new_cost) / max(cost, 1e-12)
        v, root_rot, cost = new_v, new_rot, new_cost
        if rel < w.tolerance:
            break
    final = prob.cost_terms(v, root_rot)
    qpos = np.zeros((T, humanoid.NQ))
    qpos[:, :3] = v[:, :3].numpy()
    qpos[:, 3:7] = matrix_to_quat(root_rot).numpy()
    qpos[:, 7:] = v[:, 6:].numpy()
    info = {
        "solver": "Levenberg-Marquardt, PCG inner solve",
        "cost_start": {k: round(x, 8) for k, x in start.items()},
        "cost_final": {k: round(x, 8) for k, x in final.items()},
        "steps": steps,
        "rejected_steps": rejected,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    return qpos, info


def retarget(motion, weights: FitWeights | None = None) -> RetargetResult:
    """ACCAD BvhMotion -> SMPL humanoid qpos (T, 76), plus meta describing the method."""
    _check_skeleton(motion)
    fk = TorchFK()
    try:
        scaled = scale_source(motion, fk)
        root_rot0, hinge0 = rotation_copy(scaled.level_rot, motion.names)
        glob = _copied_rotations(scaled.level_rot, motion.names)
        qpos, info = fit(scaled, root_rot0, hinge0, glob, fk, weights)
    except (torch.linalg.LinAlgError, np.linalg.LinAlgError) as e:
        raise UserError(
            f"{motion.path}: the retarget fit failed numerically ({one_line(e, 160)}); the "
            "motion is too far from a human one"
        ) from None
    if not np.isfinite(qpos).all():
        raise UserError(f"{motion.path}: the retarget fit diverged (NaN or inf in its result)")
    meta = {
        "method": METHOD,
        "scale": round(scaled.scale, 6),
        "scale_rule": "SMPL/ACCAD rest-pose vertical extent from ankle joints to head joint",
        "vertical_shift_m": round(scaled.dz, 6),
        "vertical_shift_rule": "median shift putting SMPL feet on the floor on source-planted "
        "frames",
        "source_floor_slope": [round(scaled.floor_slope[0], 6), round(scaled.floor_slope[1], 6)],
        "source_levelled": "rotated about a horizontal axis so the fitted floor is level",
        "plant_rule": f"source foot point within {PLANT_HEIGHT} m of its lowest height and "
        f"slower than {PLANT_SPEED} m/s",
        "planted_frames": dict(
            zip(humanoid.FOOT_BODIES, (int(n) for n in scaled.planted.sum(0)), strict=True)
        ),
        "weights": dataclasses.asdict(weights or FitWeights()),
        "fit": info,
    }
    return RetargetResult(qpos=qpos, meta=meta, scaled=scaled)
