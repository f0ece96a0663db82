"""The one clip format: a reference motion expressed in *our* humanoid's own kinematics.

A clip is produced from a qpos trajectory by running MuJoCo's forward kinematics on the
humanoid of :mod:`polymimic.humanoid`, so every stored body pose equals what the simulator
computes from the same qpos. Conventions (also written into each file's ``meta``):

- world frame: MuJoCo z-up, x forward; metres, seconds, radians;
- quaternions: **wxyz**;
- bodies in MJCF order (``humanoid.BODY_NAMES``), world body excluded;
- ``qvel[t]``: central difference of qpos (``mj_differentiatePos``) over frames t-1, t+1; one-sided
  at the two ends. Free-joint angular velocity is in the root's local frame, as in MuJoCo;
- ``body_lin_vel`` / ``body_ang_vel``: world-frame velocities of each body's origin, from
  ``mj_objectVelocity`` at (qpos[t], qvel[t]);
- ``foot_contacts`` (L_Ankle, L_Toe, R_Ankle, R_Toe): lowest geom point within
  ``CONTACT_HEIGHT`` of the floor and origin speed below ``CONTACT_SPEED``;
- the floor is z = 0 and the lowest geometry point over the whole clip touches it.
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from polymimic import humanoid
from polymimic.errors import UserError
from polymimic.motion.npz import NpzArchive
from polymimic.rotations import continuous_quats
from polymimic.utils import atomic_write

FORMAT_VERSION = 1
# Bounds on any clip, and on what the importers accept from a source file; beyond them a file is
# refused as damaged or in the wrong units.
MIN_FPS, MAX_FPS = 1.0, 1000.0  # Hz
MAX_POSITION_M = 1000.0  # |coordinate| of any body, m
MAX_FRAMES = 216_000  # 2 h at 30 fps
CONTACT_HEIGHT = 0.03  # m
CONTACT_SPEED = 0.3  # m/s
VELOCITY_RULE = (
    "qvel: central difference of qpos via mj_differentiatePos (one-sided at the ends); "
    "body_lin_vel/body_ang_vel: mj_objectVelocity in the world frame at the body origin"
)


class ClipError(UserError, ValueError):
    """A clip file or clip data that cannot be used; the message names the file and problem."""


@dataclass
class Clip:
    name: str
    fps: float
    qpos: np.ndarray  # (T, 76): root pos, root quat wxyz, 69 hinge angles
    qvel: np.ndarray  # (T, 75)
    body_pos: np.ndarray  # (T, 24, 3) world
    body_quat: np.ndarray  # (T, 24, 4) world, wxyz
    body_lin_vel: np.ndarray  # (T, 24, 3) world
    body_ang_vel: np.ndarray  # (T, 24, 3) world
    foot_contacts: np.ndarray  # (T, 4) bool
    source: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.qpos.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame: (T - 1) / fps."""
        return (self.num_frames - 1) / self.fps

    @property
    def dt(self) -> float:
        return 1.0 / self.fps


ARRAY_FIELDS = (
    "qpos", "qvel", "body_pos", "body_quat", "body_lin_vel", "body_ang_vel", "foot_contacts",
)  # fmt: skip


def _validate(clip: Clip, where: str) -> None:
    T = clip.qpos.shape[0] if clip.qpos.ndim == 2 else -1
    shapes = {
        "qpos": (T, humanoid.NQ),
        "qvel": (T, humanoid.NV),
        "body_pos": (T, humanoid.NUM_BODIES, 3),
        "body_quat": (T, humanoid.NUM_BODIES, 4),
        "body_lin_vel": (T, humanoid.NUM_BODIES, 3),
        "body_ang_vel": (T, humanoid.NUM_BODIES, 3),
        "foot_contacts": (T, len(humanoid.FOOT_BODIES)),
    }
    if T < 2:
        raise ClipError(f"{where}: a clip needs at least 2 frames")
    check_fps(clip.fps, where)
    for name, shape in shapes.items():
        arr = getattr(clip, name)
        if arr.shape != shape:
            raise ClipError(f"{where}: {name} has shape {arr.shape}, expected {shape}")
        if arr.dtype != bool and not np.all(np.isfinite(arr)):
            raise ClipError(f"{where}: {name} holds NaN or inf")
    far = max(float(np.abs(clip.body_pos).max()), float(np.abs(clip.qpos[:, :3]).max()))
    if far > MAX_POSITION_M:
        raise ClipError(f"{where}: a body is {far:.4g} m from the origin (more than 1 km)")


def check_fps(fps, where: str, what: str = "frame rate") -> float:
    """``fps`` as a float in [MIN_FPS, MAX_FPS] Hz, or a ClipError naming ``where``."""
    if isinstance(fps, bool) or not isinstance(fps, numbers.Real):
        raise ClipError(f"{where}: {what} must be a number, got {fps!r}")
    try:
        value = float(fps)
    except OverflowError:  # an int beyond float range
        value = math.inf
    if not MIN_FPS <= value <= MAX_FPS:  # NaN fails too
        raise ClipError(f"{where}: {what} must be {MIN_FPS:g} to {MAX_FPS:g} Hz, got {value:g}")
    return value


def save_clip(clip: Clip, path: str | Path) -> Path:
    path = Path(path)
    _validate(clip, str(path))
    meta = dict(clip.meta)
    meta.update(
        format_version=FORMAT_VERSION,
        name=clip.name,
        fps=float(clip.fps),
        source=clip.source,
        quaternion_order="wxyz",
        frame="MuJoCo z-up, x forward, metres",
        body_names=list(humanoid.BODY_NAMES),
        velocity_rule=VELOCITY_RULE,
    )
    arrays = {k: getattr(clip, k) for k in ARRAY_FIELDS}

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez_compressed(f, meta_json=np.array(json.dumps(meta)), **arrays)

    atomic_write(path, write)
    return path


def is_clip_file(path: str | Path) -> bool:
    """Whether an npz file is a polymimic clip file (holds ``meta_json``), not a source; an
    unreadable file fails as a source npz would (the archive's default error)."""
    with NpzArchive(path) as z:
        return "meta_json" in z


def load_clip(path: str | Path) -> Clip:
    path = Path(path)
    with NpzArchive(path, ClipError, "clip file", "not a polymimic clip file") as z:
        missing = [k for k in ("meta_json", *ARRAY_FIELDS) if k not in z]
        if missing:
            raise ClipError(f"{path}: not a polymimic clip file (no '{missing[0]}')")
        meta = _read_meta(path, z.array("meta_json", kinds="U"))
        arrays = {k: z.array(k, kinds="b" if k == "foot_contacts" else "f") for k in ARRAY_FIELDS}
    clip = Clip(
        name=meta.get("name") or path.stem,
        fps=check_fps(meta["fps"], str(path)),
        source=meta.get("source", ""),
        meta=meta,
        **{k: arrays[k].astype(bool if k == "foot_contacts" else np.float64) for k in arrays},
    )
    _validate(clip, str(path))
    return clip


def _read_meta(path: Path, text: np.ndarray) -> dict:
    """A clip file's meta_json: a JSON object of this format version, humanoid and fields."""
    try:
        meta = json.loads(str(text)) if text.shape == () else None
    except (ValueError, RecursionError):
        meta = None
    if not isinstance(meta, dict):
        raise ClipError(f"{path}: not a polymimic clip file (meta_json is not a JSON object)")
    if meta.get("format_version") != FORMAT_VERSION:
        version = str(meta.get("format_version"))[:20]
        raise ClipError(f"{path}: clip format version {version} unsupported")
    if meta.get("body_names") != list(humanoid.BODY_NAMES):
        raise ClipError(f"{path}: clip was made for another humanoid (body names differ)")
    if "fps" not in meta:
        raise ClipError(f"{path}: the clip's meta_json has no 'fps'")
    for key in ("name", "source"):
        if not isinstance(meta.get(key, ""), str):
            raise ClipError(f"{path}: the clip's meta_json '{key}' is not a string")
    return meta


# --------------------------------------------------------------------------------------------
# Building a clip from qpos


def finite_difference_qvel(model: mujoco.MjModel, qpos: np.ndarray, fps: float) -> np.ndarray:
    T = len(qpos)
    qvel = np.zeros((T, model.nv))
    dt = 1.0 / fps
    for t in range(T):
        a, b = max(t - 1, 0), min(t + 1, T - 1)
        mujoco.mj_differentiatePos(model, qvel[t], (b - a) * dt, qpos[a], qpos[b])
    return qvel


def forward_kinematics(model: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray | None = None):
    """Per frame: body pos, quat (wxyz), world lin/ang vel at the origin, geom lowest z."""
    T = len(qpos)
    data = mujoco.MjData(model)
    nb = humanoid.NUM_BODIES
    pos = np.zeros((T, nb, 3))
    quat = np.zeros((T, nb, 4))
    lin = np.zeros((T, nb, 3))
    ang = np.zeros((T, nb, 3))
    geom_ids = humanoid.humanoid_geom_ids(model)
    lowest = np.zeros((T, len(geom_ids)))
    res = np.zeros(6)
    for t in range(T):
        data.qpos[:] = qpos[t]
        data.qvel[:] = 0.0 if qvel is None else qvel[t]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_comVel(model, data)
        pos[t] = data.xpos[1 : nb + 1]
        quat[t] = data.xquat[1 : nb + 1]
        for b in range(nb):
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, b + 1, res, 0)
            ang[t, b], lin[t, b] = res[:3], res[3:]
        lowest[t] = humanoid.geom_lowest_z(model, data.geom_xpos, data.geom_xmat, geom_ids)
    return pos, quat, lin, ang, lowest


def clip_from_qpos(
    name: str,
    qpos: np.ndarray,
    fps: float,
    source: str = "",
    meta: dict | None = None,
    place_on_floor: bool = True,
    model: mujoco.MjModel | None = None,
) -> Clip:
    """Make a clip from a (T, 76) qpos trajectory on our humanoid.

    With ``place_on_floor`` the whole clip is shifted vertically so that its lowest geometry
    point over all frames is at z = 0.
    """
    where = source or name
    qpos = np.array(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != humanoid.NQ or len(qpos) < 2:
        raise ClipError(f"{where}: qpos must be (T>=2, {humanoid.NQ}), got {qpos.shape}")
    if not np.all(np.isfinite(qpos)):
        raise ClipError(f"{where}: qpos holds NaN or inf")
    fps = check_fps(fps, where)
    model = model or humanoid.load_model()
    qpos[:, 3:7] = continuous_quats(qpos[:, 3:7])
    if place_on_floor:
        *_, lowest = forward_kinematics(model, qpos)
        qpos[:, 2] -= lowest.min()
    qvel = finite_difference_qvel(model, qpos, fps)
    pos, quat, lin, ang, lowest = forward_kinematics(model, qpos, qvel)
    foot = [humanoid.BODY_INDEX[b] for b in humanoid.FOOT_BODIES]
    foot_low = lowest[:, foot]  # geom ids follow body order: one geom per body
    foot_speed = np.linalg.norm(lin[:, foot], axis=-1)
    contacts = (foot_low < CONTACT_HEIGHT) & (foot_speed < CONTACT_SPEED)
    info = {"contact_rule": f"lowest point < {CONTACT_HEIGHT} m and speed < {CONTACT_SPEED} m/s"}
    info.update(meta or {})
    clip = Clip(name, float(fps), qpos, qvel, pos, quat, lin, ang, contacts, source, info)
    _validate(clip, where)
    return clip
