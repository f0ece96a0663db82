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
   at one constant per contact phase (:func:`contact_pins`). Each step's model holds the floor
   rows of the bodies the step itself puts below the floor (an active-set iteration), and its
   linear system is solved roughly, by block-Jacobi preconditioned conjugate gradients; the
   fit runs in float32.

The result is a (T, 76) qpos; :func:`polymimic.motion.clip.clip_from_qpos` turns it into a clip.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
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
    "polymimic retarget v2: levelled, scaled source; rotation copy; batched Levenberg-Marquardt "
    "keypoint fit with foot planting and floor active sets"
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
    # stop after SMALL_STEPS consecutive steps lowering the cost by less than this fraction
    tolerance: float = 3e-4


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

    def astype(self, dtype) -> TorchFK:
        """The same FK computing in another dtype."""
        out = copy.copy(self)
        out.dtype = dtype
        for name in ("offsets", "geom_pos", "geom_mat", "geom_half", "geom_radius"):
            setattr(out, name, getattr(self, name).to(dtype))
        return out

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

    def lowest_points(self, pos, rot):
        """The lowest point of each body's geom (T,24,3) and its height (T,24).

        The point is the box corner or capsule end lowest in the world (the capsule's radius
        then lies straight below it); it moves with its body, which makes its Jacobian that of a
        body point.
        """
        gpos, grot = self.geoms(pos, rot)
        side = torch.sign(grot[..., 2, :]) * self.geom_half  # (T,24,3) along the geom's axes
        point = gpos - (grot * side[..., None, :]).sum(-1)
        return point, point[..., 2] - self.geom_radius

    def lowest_z(self, pos, rot):
        return self.lowest_points(pos, rot)[1]


@functools.cache
def default_fk() -> TorchFK:
    """The FK of the humanoid's default model (building one loads the model: 10+ ms)."""
    return TorchFK()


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
    fk = fk or default_fk()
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
    parent = glob[:, list(humanoid.PARENTS[1:])]
    local = np.swapaxes(parent, -1, -2) @ glob[:, 1:]  # (T, 23, 3, 3)
    hinge = continuous_euler_xyz(matrix_to_euler_xyz(local))
    return glob[:, 0], hinge.reshape(len(src_rot), humanoid.NUM_DOF)


# --------------------------------------------------------------------------------------------
# The fit


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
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
        for a, b in true_runs(planted):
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

# Solver settings of :func:`fit` (measured on walk, crawl and crouch-to-lie takes; see
# benchmarks/importer_throughput.py).
ACTIVE_SET_SOLVES = 3  # linear solves per step at most while the floor's active set settles
ACTIVE_SET_SLACK = 0.002  # m: new predicted penetrations shallower than this wait for the next step
FIT_DTYPE = torch.float32  # measured: the same figures as float64 on the three takes, 1.5x faster
# Inner solves (PCG): residual relative to the gradient, and at most so many iterations.
# The first OPENING_STEPS steps are solved accurately and without the floor's active-set
# iteration: on the crouching takes (hips near gimbal lock, several minima; B24, B25, A10)
# rough or active-set first steps settle in minima with 0.5-1.5 cm larger keypoint errors
# than v1's, this opening in ones as good or better. Then the solves are truncated
# (PCG_ACCURACY); near the optimum (the last step lowered the cost by less than
# TAIL_DECREASE) the steps go where the model is weak, which a rougher solve misses
# (TAIL_ACCURACY).
OPENING_STEPS = 3
OPENING_ACCURACY = (3e-4, 100)
PCG_ACCURACY = (0.03, 30)
TAIL_DECREASE = 0.01
TAIL_ACCURACY = (0.01, 60)
STEP_SCALES = (1.0, 0.5, 0.25)  # tried in turn along a step before the damping is raised
SMALL_STEPS = 2  # see FitWeights.tolerance


@dataclass
class _Pose:
    """The humanoid's kinematics at one iterate."""

    pos: torch.Tensor  # (T, 24, 3) body origins
    rot: torch.Tensor  # (T, 24, 3, 3) body rotations
    lowest: torch.Tensor  # (T, 24, 3) lowest point of each body's geom
    low: torch.Tensor  # (T, 24) its height above the floor (capsule radius included)


@dataclass
class _Linear:
    """The Gauss-Newton model of the cost about one point, with the floor term kept apart: its
    rows are active only where a body is (predicted) below the floor, which the step decides."""

    H: torch.Tensor  # (T, 75, 75) per-frame J^T J of every other term
    g: torch.Tensor  # (T, 75) their gradient J^T r, plus the smoothness gradient S v
    low: torch.Tensor  # (T, 24) lowest geometry height of each body [m]
    low_jac: torch.Tensor  # (T, 24, 75) its Jacobian


def _point_jacobian(points, axes, moments, mask, out) -> None:
    """Jacobians (T,K,3,75) of points (T,K,3) fixed to bodies, written into ``out``.

    The root position moves every point by itself; rotational unknown i (world axis ``u_i``
    through the pivot ``p_i``, moment ``m_i = u_i x p_i``) moves a point x of its subtree
    (``mask`` (K,1,72)) by ``u_i x (x - p_i) = -(x x u_i + m_i)``.
    """
    T, K = points.shape[:2]
    out[..., :3] = torch.eye(3, dtype=points.dtype)
    x_cross_u = torch.bmm(skew(points).reshape(T, 3 * K, 3), axes.transpose(1, 2))
    rot = out[..., 3:]
    torch.add(x_cross_u.view(T, K, 3, -1), moments.transpose(1, 2)[:, None], out=rot)
    rot.mul_(-mask)


def _height_jacobian(points, axes, moments, mask) -> torch.Tensor:
    """Jacobians (T,K,75) of the heights of points (T,K,3); ``mask`` (K,72) as above."""
    T, K = points.shape[:2]
    out = torch.empty(T, K, NV_FIT, dtype=points.dtype)
    out[..., :3] = torch.tensor([0.0, 0.0, 1.0], dtype=points.dtype)
    # (u_i x x)_z - m_iz = u_x x_y - u_y x_x - m_z
    u, m, x = axes.transpose(1, 2)[:, None], moments[:, None, :, 2], points[..., None]
    rot = out[..., 3:]
    torch.mul(u[:, :, 0], x[:, :, 1], out=rot)
    rot.addcmul_(u[:, :, 1], x[:, :, 0], value=-1.0).sub_(m).mul_(mask)
    return out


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
        self.kp_w = torch.tensor(kp_w, dtype=dt)[:, None]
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
        self.foot_kp = [self.kp_body.index(b) for b in self.foot_body]
        # the bodies of the points that gradient() sums forces at
        self.gradient_bodies = self.kp_body + 2 * self.foot_body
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
        self.moved_by = self.subtree.T.contiguous()  # (24, 72): body b moves with unknown i
        self.rot_ws = self.subtree * torch.tensor(rot_w, dtype=dt)[:, None]  # (T, 72, 24)
        # (T, 72, 72): 2 sum_b w_tb S_ib S_jb, the rotation term's weights (see linearize)
        self.rot_sws2 = 2.0 * (self.rot_ws @ self.subtree.T)

    def kinematics(self, v, root_rot) -> _Pose:
        pos, rot = self.fk(v[:, :3], root_rot, v[:, 6:])
        return _Pose(pos, rot, *self.fk.lowest_points(pos, rot))

    def residuals(self, v, root_rot, with_jacobian: bool = False, pose: _Pose | None = None):
        """The weighted residuals by term; with_jacobian: also the Gauss-Newton H and g (no
        smoothness) with the floor rows of the bodies now below the floor."""
        T, hinge, fb = len(v), v[:, 6:], self.foot_body
        pose = pose or self.kinematics(v, root_rot)
        pos, rot, low = pose.pos, pose.rot, pose.low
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
        lin = self.linearize(v, root_rot)
        H, g = self.with_floor(lin, lin.low < 0)
        return res, H, g - self.smooth_apply(v)

    def _axes(self, pose: _Pose, v, root_rot):
        """World axes (T,72,3) of the rotational unknowns and their moments about the origin."""
        T, nh = len(v), humanoid.NUM_BODIES - 1
        rp = pose.rot[:, list(humanoid.PARENTS[1:])]  # (T, 23, 3, 3)
        alpha = v[:, 6:].reshape(T, nh, 3)[..., :1]
        u_b = rp[..., 1] * torch.cos(alpha) + rp[..., 2] * torch.sin(alpha)
        hinge_axes = torch.stack([rp[..., 0], u_b, pose.rot[:, 1:, :, 2]], 2).reshape(T, -1, 3)
        axes = torch.cat([root_rot.transpose(1, 2), hinge_axes], 1)
        return axes, torch.cross(axes, pose.pos[:, self.pivot], dim=-1)

    def gradient(self, pose: _Pose, axes, moments, v) -> torch.Tensor:
        """J^T r of every term but the floor, plus the smoothness gradient S v (T, 75).

        The point terms are summed as forces f at points x: the root position gets sum f, a
        rotational unknown i gets u_i . sum over its subtree of (x - p_i) x f.
        """
        fb, hinge, K, F = self.foot_body, v[:, 6:], len(self.kp_body), len(self.foot_body)
        points = torch.cat([pose.pos[:, self.kp_body], pose.pos[:, fb], pose.lowest[:, fb]], 1)
        forces = torch.zeros_like(points)
        forces[:, :K] = (points[:, :K] - self.kp_tgt) * self.kp_w
        forces[:, K : K + F, :2] = (pose.pos[:, fb, :2] - self.pin) * self.pxy_sw**2
        forces[:, K + F :, 2] = pose.low[:, fb] * self.ph_sw**2
        mask = self.subtree[:, self.gradient_bodies]  # (72, P)
        force_sum = torch.matmul(mask, forces)  # (T, 72, 3)
        torque_sum = torch.matmul(mask, torch.cross(points, forces, dim=-1))
        g = torch.empty(len(v), NV_FIT, dtype=self.dtype)
        g[:, :3] = forces.sum(1)
        g[:, 3:] = (axes * torque_sum).sum(-1) - (moments * force_sum).sum(-1)
        # rotation term: <[u_i]x R_b, R_b - G_b> = -u_i . ax(G_b R_b^T) (see linearize)
        n = self.rot_tgt @ pose.rot.transpose(-1, -2)
        ax = torch.stack(
            [n[..., 2, 1] - n[..., 1, 2], n[..., 0, 2] - n[..., 2, 0], n[..., 1, 0] - n[..., 0, 1]],
            -1,
        )  # (T, 24, 3)
        g[:, 3:] -= (axes * torch.bmm(self.rot_ws, ax)).sum(-1)
        over = torch.relu(hinge.abs() - self.lim) * torch.sign(hinge)
        g[:, 6:] += self.limit_sw**2 * over + self.prior_w * (hinge - self.hinge0)
        return g + self.smooth_apply(v)

    def linearize(self, v, root_rot, pose: _Pose | None = None) -> _Linear:
        pose = pose or self.kinematics(v, root_rot)
        U, moments = self._axes(pose, v, root_rot)
        T, hinge = len(v), v[:, 6:]
        low_jac = _height_jacobian(pose.lowest, U, moments, self.moved_by)  # (T, 24, 75)
        # rows: keypoints (K x 3), plant heights (4), plant xy (4 x 2)
        fb, K, F = self.foot_body, len(self.kp_body), len(self.foot_body)
        J = torch.empty(T, 3 * K + 3 * F, NV_FIT, dtype=self.dtype)
        kp_jac = J[:, : 3 * K].view(T, K, 3, NV_FIT)
        kp_mask = self.moved_by[self.kp_body, None]
        _point_jacobian(pose.pos[:, self.kp_body], U, moments, kp_mask, kp_jac)
        J[:, 3 * K + F :] = (kp_jac[:, self.foot_kp, :2] * self.pxy_sw[..., None]).reshape(
            T, 2 * F, NV_FIT
        )
        kp_jac.mul_(self.kp_sw[..., None])
        J[:, 3 * K : 3 * K + F] = low_jac[:, fb] * self.ph_sw[..., None]
        H = torch.bmm(J.transpose(1, 2), J)
        # Rotation term in closed form: d(R_b)/d(theta_i) = [u_i]x R_b, so with orthonormal R_b
        # <[u_i]x R_b, [u_j]x R_b> = 2 u_i.u_j and <[u_i]x R_b, R_b - G_b> = -u_i . ax(G_b R_b^T).
        H[:, 3:, 3:].addcmul_(torch.bmm(U, U.transpose(1, 2)), self.rot_sws2)
        # hinge limits and the prior: diagonal
        over = (hinge.abs() > self.lim).to(self.dtype)
        torch.diagonal(H, dim1=1, dim2=2)[:, 6:].add_(self.limit_sw**2 * over + self.prior_w)
        g = self.gradient(pose, U, moments, v)
        return _Linear(H=H, g=g, low=pose.low, low_jac=low_jac)

    def with_floor(self, lin: _Linear, active, frames=None):
        """H and g of the model with the floor rows of the ``active`` (T,24) bodies, for all
        frames or only the given ones."""
        H, g, low, low_jac = lin.H, lin.g, lin.low, lin.low_jac
        if frames is not None:
            H, g, low, low_jac = H[frames], g[frames], low[frames], low_jac[frames]
            active = active[frames]
        rows = low_jac * (active * self.floor_sw)[..., None]
        g = g + (rows * (low * self.floor_sw)[..., None]).sum(1)
        return torch.baddbmm(H, rows.transpose(1, 2), rows), g

    def model_decrease(self, lin: _Linear, dv):
        """The cost decrease that the model predicts for the step ``s * dv``, as a function of
        s, with the floor term exact (piecewise); and the predicted heights at s = 1."""
        fs2 = self.floor_sw**2
        gd = float((lin.g * dv).sum())
        dHd = float((dv * (torch.bmm(lin.H, dv[..., None])[..., 0] + self.smooth_apply(dv))).sum())
        dlow = torch.bmm(lin.low_jac, dv[..., None])[..., 0]
        floor_now = fs2 * float((torch.relu(-lin.low) ** 2).sum())

        def decrease(s: float) -> float:
            floor = fs2 * float((torch.relu(-(lin.low + s * dlow)) ** 2).sum())
            return -(s * gd + 0.5 * s * s * dHd + floor - floor_now)

        return decrease, lin.low + dlow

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

    @functools.cached_property
    def _smooth_band(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Diagonals of S = D2^T W D2: S[t, t] (T, 75), S[t, t-1] (T-1, 75), S[t, t-2] (T-2, 75)."""
        T = self.T
        band = [torch.zeros(max(T - k, 0), dtype=self.dtype) for k in range(3)]
        stencil = (1.0, -2.0, 1.0)  # each second difference x[t] - 2 x[t+1] + x[t+2]
        for i in range(3):
            for j in range(i, 3):
                band[j - i][i : i + T - 2] += stencil[i] * stencil[j]  # S[m+i, m+j], all m
        return tuple(b[:, None] * self.smooth_w for b in band)

    def smooth_diag(self) -> torch.Tensor:
        return self._smooth_band[0]

    @property
    def smooth_offdiag(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self._smooth_band[1], self._smooth_band[2]

    def cost_terms(self, v, root_rot, pose: _Pose | None = None) -> dict[str, float]:
        res = self.residuals(v, root_rot, pose=pose)
        out = {k: float((r**2).sum()) for k, r in res.items()}
        out["smooth"] = float((v * self.smooth_apply(v)).sum())
        return out


class _DampedSystem:
    """The LM system (blockdiag(H) + S + D) x = b, D = lam (diag(H) + diag(S)) (Marquardt).

    Solved by conjugate gradients preconditioned with the inverse of each frame's own block
    M_t = H_t + diag(S)_t + D_t, in Eisenstat's form: with A = M + E (E: the smoothness coupling
    between frames), A z = r + E z for z = M^-1 r, so an iteration costs one block product.
    """

    def __init__(self, prob: _Problem, H, lam: float):
        """``H`` (T,75,75) is taken over: its blocks become the M_t."""
        self.prob, self.lam = prob, lam
        self.sdiag = prob.smooth_diag()
        self.blocks = H
        self.chol = self._damp_and_factor(H, self.sdiag)

    def _damp_and_factor(self, H, sdiag):
        """Turns the blocks H (F,75,75) into the M_t in place; returns their Cholesky factors."""
        diag = torch.diagonal(H, dim1=1, dim2=2)
        scale = diag + sdiag + 1e-6
        diag.add_(sdiag + self.lam * scale)
        chol, info = torch.linalg.cholesky_ex(H.mT)  # symmetric: the column-major view
        extra = 1e-5
        while bool(info.any()):  # rounding left a block indefinite: damp those blocks more
            bad = info > 0
            H[bad] += torch.diag_embed(extra * scale[bad])
            chol[bad], info[bad] = torch.linalg.cholesky_ex(H[bad])
            extra *= 10.0
        return chol

    def update(self, frames, H_frames) -> None:
        """New blocks for some frames (after a change of the floor's active set)."""
        self.chol[frames] = self._damp_and_factor(H_frames, self.sdiag[frames])
        self.blocks[frames] = H_frames

    def coupling(self, x):
        """E x: the smoothness coupling between frames (S without its diagonal)."""
        near, far = self.prob.smooth_offdiag
        out = torch.zeros_like(x)
        out[1:].addcmul_(near, x[:-1])
        out[:-1].addcmul_(near, x[1:])
        out[2:].addcmul_(far, x[:-2])
        out[:-2].addcmul_(far, x[2:])
        return out

    def apply(self, x):
        return (self.blocks @ x[..., None])[..., 0] + self.coupling(x)

    def solve(self, b, x0, rtol: float, iterations: int):
        """An approximate solution, from x0 (or 0), and the number of block products spent."""

        def precond(r):  # M^-1 r by two triangular solves (cheaper than forming M^-1)
            y = torch.linalg.solve_triangular(self.chol, r[..., None], upper=False)
            return torch.linalg.solve_triangular(self.chol.mT, y, upper=True)[..., 0]

        x = torch.zeros_like(b) if x0 is None else x0.clone()
        r = b.clone() if x0 is None else b - self.apply(x)
        products = 0 if x0 is None else 1
        b_norm = float(b.norm()) or 1.0
        p = Ap = None
        rz = 0.0
        for _ in range(iterations):
            if float(r.norm()) < rtol * b_norm:
                break
            z = precond(r)
            products += 1
            rz, rz_old = float(torch.vdot(r.view(-1), z.view(-1))), rz
            if p is None:
                p, Ap = z, r + self.coupling(z)
            else:
                beta = rz / rz_old
                Ap.mul_(beta).add_(r).add_(self.coupling(z))  # A (z + beta p), as A z = r + E z
                p.mul_(beta).add_(z)
            alpha = rz / float(torch.vdot(p.view(-1), Ap.view(-1)))
            x.add_(p, alpha=alpha)
            r.sub_(Ap, alpha=alpha)
        return x, products


def _lm_step(prob: _Problem, lin: _Linear, lam: float, dv0, counts: dict, phase: str):
    """The step for damping lam and the model's predicted decrease along it (a function of the
    step's scale). ``phase``: "opening", "main" or "tail" (see OPENING_STEPS).

    The floor's active set (bodies whose floor rows are in the model) starts as the bodies
    below the floor; except in an opening step it is then updated to those the step puts below
    it (primal-dual active set), while a step puts new bodies deeper than ACTIVE_SET_SLACK; of
    the steps tried, the one with the largest predicted decrease is returned.
    """
    accuracy = {"opening": OPENING_ACCURACY, "main": PCG_ACCURACY, "tail": TAIL_ACCURACY}[phase]
    active = lin.low < 0
    H, g = prob.with_floor(lin, active)
    system = _DampedSystem(prob, H, lam)
    dv, best = dv0, None
    for _ in range(1 if phase == "opening" else ACTIVE_SET_SOLVES):
        dv, n = system.solve(-g, dv, *accuracy)
        counts["linear_solves"] += 1
        counts["block_products"] += n
        decrease, low_new = prob.model_decrease(lin, dv)
        if best is None or decrease(1.0) > best[1](1.0):
            best = (dv, decrease)
        if not ((low_new < -ACTIVE_SET_SLACK) & ~active).any():
            break
        new_active = low_new < 0
        frames = torch.nonzero((new_active != active).any(1))[:, 0]
        active = new_active
        H_frames, g_frames = prob.with_floor(lin, active, frames)
        system.update(frames, H_frames)
        g[frames] = g_frames
    return best


def _line_search(prob: _Problem, v, root_rot, dv, decrease, cost: float):
    """The first of STEP_SCALES along dv that lowers the cost: (scale, v, root_rot, cost, gain
    ratio, pose), or None."""
    for s in STEP_SCALES:
        predicted = decrease(s)
        if predicted <= 0:
            continue
        new_v = v + s * dv
        new_rot = root_rot @ axis_angle_to_matrix(s * dv[:, 3:6])
        pose = prob.kinematics(new_v, new_rot)
        new_cost = sum(prob.cost_terms(new_v, new_rot, pose).values())
        if new_cost < cost:
            return s, new_v, new_rot, new_cost, (cost - new_cost) / predicted, pose
    return None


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
    (one 75x75 block per frame) and S is the second-difference smoothness coupling frames. The
    floor rows in J^T J are those of the bodies the step itself puts below the floor (an
    active-set iteration, :func:`_lm_step`): without them a step pushes bodies resting near the
    floor into it and gets rejected, over and over. The system is solved roughly (truncated
    preconditioned conjugate gradients, :class:`_DampedSystem`); a step that does not lower the
    cost is tried at half and a quarter length before the damping is raised.
    """
    threads = torch.get_num_threads()
    # Many small batched ops: a second thread saves 8 % of the wall time for 80 % more CPU time
    # (walk take, 2 cores), and costs far more on a machine shared with other jobs.
    torch.set_num_threads(1)
    try:
        return _fit(scaled, root_rot0, hinge0, glob_rot, fk, weights or FitWeights())
    finally:
        torch.set_num_threads(threads)


def _fit(scaled, root_rot0, hinge0, glob_rot, fk, w: FitWeights) -> tuple[np.ndarray, dict]:
    prob = _Problem(scaled, hinge0, glob_rot, fk.astype(FIT_DTYPE), w)
    T = prob.T
    v = torch.zeros(T, NV_FIT, dtype=prob.dtype)
    v[:, :3] = torch.tensor(scaled.joint(KEYPOINT_MAP["Pelvis"][0]))
    v[:, 6:] = torch.tensor(hinge0)
    root_rot = torch.tensor(root_rot0, dtype=prob.dtype)
    t0 = time.perf_counter()
    start = prob.cost_terms(v, root_rot)
    cost = sum(start.values())
    lam, nu = 1e-2, 2.0
    counts = dict.fromkeys(("steps", "rejected_steps", "linear_solves", "block_products"), 0)
    dv_prev, small, pose, tail = None, 0, None, False
    for _ in range(w.iterations):
        lin = prob.linearize(v, root_rot, pose)
        accepted = None
        while accepted is None and lam <= 1e8:
            phase = "opening" if counts["steps"] < OPENING_STEPS else "tail" if tail else "main"
            dv, decrease = _lm_step(prob, lin, lam, dv_prev, counts, phase)
            accepted = _line_search(prob, v, root_rot, dv, decrease, cost)
            if accepted is None:
                counts["rejected_steps"] += 1
                lam *= nu
                nu *= 2.0
        if accepted is None:
            break
        s, v, root_rot, new_cost, rho, pose = accepted
        # gain ratio against the (undamped) model: Nielsen's damping update on a full step; a
        # shortened step says the model reached too far
        lam *= max(1.0 / 3.0, 1.0 - (2.0 * min(rho, 1.0) - 1.0) ** 3) if s == 1.0 else 1.0 / s
        nu = 2.0
        dv_prev = s * dv
        counts["steps"] += 1
        small = small + 1 if cost - new_cost < w.tolerance * cost else 0
        tail = cost - new_cost < TAIL_DECREASE * cost
        cost = new_cost
        if small >= SMALL_STEPS:
            break
    final = prob.cost_terms(v, root_rot)
    qpos = np.zeros((T, humanoid.NQ))
    qpos[:, :3] = v[:, :3].numpy()
    qpos[:, 3:7] = matrix_to_quat(root_rot).numpy()
    qpos[:, 7:] = v[:, 6:].numpy()
    info = {
        "solver": "Levenberg-Marquardt with floor active-set steps, truncated block-Jacobi PCG",
        "cost_start": {k: round(x, 8) for k, x in start.items()},
        "cost_final": {k: round(x, 8) for k, x in final.items()},
        **counts,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    return qpos, info


def retarget(motion, weights: FitWeights | None = None) -> RetargetResult:
    """ACCAD BvhMotion -> SMPL humanoid qpos (T, 76), plus meta describing the method."""
    _check_skeleton(motion)
    fk = default_fk()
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
