"""AMASS npz (SMPL-H or SMPL-X body pose) <-> the one clip format on our SMPL humanoid.

Our humanoid *is* the SMPL neutral mean-shape skeleton, so no IK is needed: each SMPL joint
rotation becomes the rotation of the MJCF body of the same joint. The source's betas and gender
are recorded in the clip's meta but not applied (the skeleton is the fixed neutral shape), and
the 30 SMPL-H/SMPL-X finger joints are ignored. SMPL's two hand joints (L_Hand, R_Hand, the
humanoid's hand hinges) have no slot in SMPL-H or SMPL-X: they are read from SMPL-layout poses
(72 numbers a frame, as in PHC pickles) and from our own key :data:`HAND_POSE_KEY`, else zero.

Files written (:func:`export_amass`; keys as AMASS, GMR and ProtoMotions read them):

- ``amass`` (SMPL-H, ``<clip>_poses.npz``, the name AMASS's tools glob): ``poses`` (T, 156),
  ``trans``, ``betas`` (16), ``gender``, ``dmpls`` (T, 8), ``mocap_framerate``;
- ``amass-smplx`` (SMPL-X as AMASS stage-ii, ``<clip>_stageii.npz``): ``root_orient``,
  ``pose_body`` (63), ``pose_hand`` (90), ``pose_jaw`` (3), ``pose_eye`` (6), ``poses`` (165:
  root, body, jaw, eyes, hands), ``trans``, ``betas`` (16), ``gender``, ``mocap_frame_rate``,
  ``surface_model_type``;
- both: both frame-rate spellings, zero fingers/jaw/eyes, neutral gender and zero betas (the
  shape the motion was made on), :data:`HAND_POSE_KEY`, ``up_axis`` ("z"), ``pelvis_convention``
  and the clip's ``licence`` / ``attribution`` where it has them.

Frames (pinned by tests/test_amass.py):

- AMASS's world is z-up and is used as our world unchanged: ``trans`` is not rotated.
- SMPL's body rest frame is x left, y up, z forward; our body frames (all parallel to the world
  in the T-pose) are that frame permuted, ``v_mj = P v_smpl`` with ``(x, y, z)_mj =
  (z, x, y)_smpl`` (``P`` = 120 deg about (1, 1, 1), quaternion wxyz (0.5, 0.5, 0.5, 0.5)).
- A global rotation ``G_smpl`` (body rest frame -> world) becomes ``G_mj = G_smpl P^T``; a local
  (parent-relative) rotation becomes ``L_mj = P L_smpl P^T``, i.e. its rotation vector is
  permuted like any vector. ``L_mj`` is then split into the body's x, y, z hinge angles
  (``L = Rx(a) Ry(b) Rz(c)``).
- So ``root_orient = 0`` lies the body down (SMPL up = world y). The common AMASS standing
  ``root_orient = (pi/2, 0, 0)`` stands it upright facing world -y; ``root_orient = 2pi/3 *
  (1, 1, 1)/sqrt(3)`` stands it upright facing +x with an identity root quaternion.
- SMPL poses its root about the template pelvis joint ``J0`` and then adds ``trans``, so the
  pelvis is at ``trans + J0`` (``J0`` = the neutral template pelvis location, unrotated, in
  world axes), as in AMASS and PHC; ProtoMotions and MimicKit put the pelvis at ``trans``.
  Import uses ``trans + J0``, export writes ``trans = pelvis - J0``; the clip is then put on
  the floor by :func:`polymimic.motion.clip.clip_from_qpos`.
- A y-up source is turned z-up after reading (:mod:`polymimic.motion.upaxis`).
"""

from __future__ import annotations

import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from polymimic import humanoid
from polymimic import rotations as rot
from polymimic.errors import UserError
from polymimic.motion.clip import MAX_FRAMES, MAX_POSITION_M, Clip, check_fps, clip_from_qpos
from polymimic.motion.npz import NpzArchive, one_line
from polymimic.motion.upaxis import orient_z_up
from polymimic.utils import atomic_write

# v_mj = P @ v_smpl: (x_mj, y_mj, z_mj) = (z_smpl, x_smpl, y_smpl).
P_SMPL_TO_MJ = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# The neutral SMPL template pelvis joint J0 (the root "offset" of humanoid.BODIES).
PELVIS_TEMPLATE = np.array(humanoid.BODIES[0].offset_smpl, dtype=np.float64)

NUM_SMPL_BODY_JOINTS = 22  # root + 21 body joints; 22, 23 are the SMPL hands
SMPLH_POSE_DIM = 156
FRAME_RATE_KEYS = ("mocap_framerate", "mocap_frame_rate", "fps")
HAND_POSE_KEY = "pose_smpl_hands"  # ours: (T, 6) rotation vectors of SMPL L_Hand, R_Hand
NUM_BETAS = 16  # AMASS's SMPL-H and SMPL-X files carry 16
NUM_DMPLS = 8
EXTRA_KEY_BYTES = 1 << 16  # the most a small key (gender, betas, licence, ...) may store
LICENCE_KEYS = ("licence", "license", "attribution")  # string keys carried into the clip
PELVIS_CONVENTION = (
    "pelvis = trans + J0, J0 = the neutral SMPL template pelvis joint "
    f"({', '.join(f'{x:.4f}' for x in PELVIS_TEMPLATE)}) m, as in AMASS and PHC; ProtoMotions "
    "and MimicKit put the pelvis at trans"
)
SKELETON_NOTE = "neutral mean-shape SMPL skeleton: the source's betas and gender are not applied"
# --format -> the file name ending AMASS's tools glob for it
EXPORT_SUFFIXES = {"amass": "_poses.npz", "amass-smplx": "_stageii.npz"}
MAX_ROTATION_RAD = 1000.0  # |axis-angle component|; recordings stay within a few turns
_NUMERIC = "iuf"  # dtype kinds accepted for poses, translations and frame rates

# For MJCF body b = 1..23, the index (0..22) of its SMPL joint among the non-root joints.
_MJ_HINGE_FROM_SMPL = np.array([humanoid.MJCF_TO_SMPL[b] - 1 for b in range(1, 24)])
# For SMPL joint j = 1..23, the index (0..22) of its MJCF body among the non-root bodies.
_SMPL_FROM_MJ_HINGE = np.array([humanoid.SMPL_TO_MJCF[j] - 1 for j in range(1, 24)])


def _fail(path, problem: str):
    raise UserError(f"{path}: {problem}")


def _read(path: Path, fps_in: float | None = None):
    """-> (aa (T, 24, 3) SMPL order local rotation vectors, trans (T, 3), fps, model kind).
    ``fps_in``: the source frame rate of a file that stores none."""
    with NpzArchive(path) as z:
        keys = set(z.keys)

        def get(key):
            return z.array(key, kinds=_NUMERIC)

        if "root_orient" in keys and "pose_body" in keys:
            kind = "smplx"
            root, body = get("root_orient"), get("pose_body")
            if root.ndim != 2 or root.shape[1] != 3:
                _fail(path, f"root_orient has shape {root.shape}, expected (T, 3)")
            if body.ndim != 2 or body.shape[1] != 63:
                _fail(path, f"pose_body has shape {body.shape}, expected (T, 63)")
            if len(root) != len(body):
                _fail(path, f"root_orient has {len(root)} frames but pose_body {len(body)}")
            pose = np.concatenate([root, body], axis=1)
            pose_key = "root_orient/pose_body"
        elif "poses" in keys:
            kind = "smplh"
            pose = get("poses")
            if pose.ndim != 2 or pose.shape[1] < 3 * NUM_SMPL_BODY_JOINTS:
                _fail(path, f"poses has shape {pose.shape}, expected (T, 156) axis-angle")
            pose_key = "poses"
        else:
            _fail(
                path,
                "missing pose keys: expected 'poses' (SMPL-H) or 'root_orient' + 'pose_body' "
                f"(SMPL-X); the file has {z.describe_keys()}",
            )
        if "trans" not in keys:
            _fail(path, f"missing key 'trans'; the file has {z.describe_keys()}")
        trans = get("trans")
        rate_key = next((k for k in FRAME_RATE_KEYS if k in keys), None)
        if rate_key is None and fps_in is None:
            _fail(path, f"missing frame rate key ({', '.join(FRAME_RATE_KEYS)}); give --fps-in")
        rate = z.array(rate_key) if rate_key else np.array(float(fps_in))
    if trans.ndim != 2 or trans.shape[1] != 3:
        _fail(path, f"trans has shape {trans.shape}, expected (T, 3)")
    if len(trans) != len(pose):
        _fail(path, f"{pose_key} has {len(pose)} frames but trans has {len(trans)}")
    if len(pose) < 2:
        _fail(path, f"needs at least 2 frames, got {len(pose)}")
    fps = _source_rate(path, rate_key or "--fps-in", rate)
    pose = pose[:, : 3 * NUM_SMPL_BODY_JOINTS].astype(np.float64)
    trans = trans.astype(np.float64)
    bad = ~(np.isfinite(pose).all(axis=1) & np.isfinite(trans).all(axis=1))
    if bad.any():
        frames = np.flatnonzero(bad)
        _fail(path, f"{len(frames)} frame(s) hold NaN or inf, first at frame {frames[0]}")
    _check_ranges(path, pose, trans)
    aa = np.zeros((len(pose), 24, 3))
    aa[:, :NUM_SMPL_BODY_JOINTS] = pose.reshape(len(pose), NUM_SMPL_BODY_JOINTS, 3)
    return aa, trans, fps, kind


def _source_rate(path, key: str, rate: np.ndarray) -> float:
    """The file's frame rate: one real number in clip.py's [MIN_FPS, MAX_FPS] Hz."""
    if rate.size != 1 or rate.dtype.kind not in _NUMERIC:
        _fail(path, f"{key} must be one number, got {one_line(repr(rate), 60)}")
    return check_fps(float(rate.reshape(-1)[0]), str(path), key)


def _check_ranges(path, pose: np.ndarray, trans: np.ndarray) -> None:
    """Refuse translations beyond 1 km and rotation vectors no recording holds."""
    far = np.abs(trans).max(axis=1)
    if (far > MAX_POSITION_M).any():
        t = int(np.argmax(far))
        _fail(path, f"trans is {far[t]:.4g} m from the origin at frame {t} (more than 1 km)")
    angle = np.abs(pose).max(axis=1)
    if (angle > MAX_ROTATION_RAD).any():
        t = int(np.argmax(angle))
        _fail(path, f"a rotation of {angle[t]:.4g} rad at frame {t} is not a pose")


def _sample_times(path, num_frames: int, src_fps: float, fps: float, start_s, end_s):
    duration = (num_frames - 1) / src_fps
    start = 0.0 if start_s is None else float(start_s)
    end = duration if end_s is None else float(end_s)
    if not (np.isfinite(start) and np.isfinite(end)):
        _fail(path, f"crop times must be finite, got start_s={start_s}, end_s={end_s}")
    if start < 0:
        _fail(path, f"start_s must be >= 0, got {start}")
    if end > duration + 0.5 / src_fps:
        _fail(path, f"end_s={end} is beyond the motion's end at {duration:.4f} s")
    end = min(end, duration)
    if end <= start:
        _fail(path, f"empty crop: start_s={start} is not before end_s={end}")
    count = int(np.floor((end - start) * fps + 1e-6)) + 1
    if count > MAX_FRAMES:
        _fail(path, f"{count} frames at {fps:g} fps is more than a clip holds ({MAX_FRAMES})")
    if count < 2:
        _fail(path, f"crop {start}..{end} s holds fewer than 2 frames at {fps} fps")
    return start + np.arange(count) / fps


def _resample(aa: np.ndarray, trans: np.ndarray, src_fps: float, times: np.ndarray):
    """Slerp joint rotations, lerp translation at `times` (s) -> (quats (T', 24, 4), trans)."""
    q = rot.quat_from_axis_angle(torch.from_numpy(aa))
    u = times * src_fps
    i0 = np.clip(np.floor(u + 1e-6).astype(np.int64), 0, len(aa) - 2)
    w = np.clip(u - i0, 0.0, 1.0)
    w[w < 1e-9] = 0.0
    wt = torch.from_numpy(w)[:, None, None]
    q = rot.quat_slerp(q[i0], q[i0 + 1], wt)
    trans = trans[i0] + w[:, None] * (trans[i0 + 1] - trans[i0])
    return q, trans


def smpl_to_qpos(quats: torch.Tensor, trans: np.ndarray) -> np.ndarray:
    """SMPL local joint quaternions (T, 24, 4) wxyz, SMPL order + AMASS trans -> qpos (T, 76)."""
    P = torch.from_numpy(P_SMPL_TO_MJ)
    m = rot.quat_to_matrix(quats.to(torch.float64))
    root = m[:, 0] @ P.T  # G_mj = G_smpl P^T
    local = P @ m[:, 1:] @ P.T  # L_mj = P L_smpl P^T
    euler = rot.matrix_to_euler_xyz(local).numpy()[:, _MJ_HINGE_FROM_SMPL]
    hinges = rot.continuous_euler_xyz(euler)
    qpos = np.zeros((len(trans), humanoid.NQ))
    qpos[:, :3] = trans + PELVIS_TEMPLATE
    qpos[:, 3:7] = rot.matrix_to_quat(root).numpy()
    qpos[:, 7:] = hinges.reshape(len(trans), -1)
    return qpos


def qpos_to_smpl(qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """qpos (T, 76) -> (SMPL axis-angle (T, 24, 3) in SMPL order, AMASS trans (T, 3))."""
    qpos = np.asarray(qpos, dtype=np.float64)
    P = torch.from_numpy(P_SMPL_TO_MJ)
    qp = torch.from_numpy(qpos)
    root = rot.quat_to_matrix(qp[:, 3:7]) @ P  # G_smpl = G_mj P
    hinges = qp[:, 7:].reshape(len(qpos), 23, 3)
    local = P.T @ rot.euler_xyz_to_matrix(hinges) @ P
    aa = torch.zeros(len(qpos), 24, 3, dtype=torch.float64)
    aa[:, 0] = rot.quat_to_axis_angle(rot.matrix_to_quat(root))
    aa[:, 1:] = rot.quat_to_axis_angle(rot.matrix_to_quat(local))[:, _SMPL_FROM_MJ_HINGE]
    return aa.numpy(), qpos[:, :3] - PELVIS_TEMPLATE


@dataclass
class SmplMotion:
    """An SMPL-family body motion as a file gives it, before it becomes a clip."""

    aa: np.ndarray  # (T, 24, 3) local rotation vectors, SMPL joint order (hands may be zero)
    trans: np.ndarray  # (T, 3) SMPL trans in the source world: pelvis = trans + J0
    fps: float  # the source frame rate
    model: str  # "smplh", "smplx" or "smpl"
    source: str  # the file it came from
    gender: str | None = None
    betas: list[float] | None = None
    up: str | None = None  # the file's own statement of its up axis, "y" or "z"
    meta: dict = field(default_factory=dict)  # what else the reader knows (keys, licence)


def check_fps_in(fps_in, where="--fps-in") -> float | None:
    """A source frame rate given by the user: None, or one number > 0."""
    if fps_in is None:
        return None
    return check_fps(float(fps_in), where, "the source frame rate")


def source_rate(where, stored: float | None, fps_in: float | None) -> float:
    """The source frame rate: the file's, or --fps-in for a file without one (both: they agree)."""
    if stored is None:
        if fps_in is None:
            raise UserError(f"{where}: the file stores no frame rate; give it with --fps-in")
        return fps_in
    if fps_in is not None and abs(stored - fps_in) > 1e-6 * stored:
        raise UserError(f"{where}: the file says {stored:g} fps but --fps-in says {fps_in:g}")
    return stored


def text_value(value, limit: int = 2000) -> str | None:
    """A string stored in a file (str, bytes, 0-d str array, number), or None."""
    if isinstance(value, np.ndarray):
        if value.size != 1 or value.dtype.kind not in "USifu":
            return None
        value = value.reshape(-1)[0]
    if isinstance(value, (bytes, np.bytes_)):
        value = value.decode("utf-8", "replace")
    if isinstance(value, (str, np.str_, int, float, np.integer, np.floating)):
        return str(value)[:limit]
    return None


def betas_value(value) -> list[float] | None:
    """Shape coefficients stored in a file (at most 400 finite numbers), or None."""
    try:
        b = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    if b.size > 400 or not np.all(np.isfinite(b)):
        return None
    return [round(float(x), 6) for x in b]


def up_value(value) -> str | None:
    """An up-axis key's value ("y", "Y_UP", "z-up", ...) -> "y" / "z", or None."""
    text = (text_value(value) or "").strip().lower()
    return text[0] if text[:1] in ("y", "z") else None


def _read_extras(path: Path, num_frames: int) -> dict:
    """The small keys of an AMASS-style npz beside its poses: gender, betas, our hand pose,
    the up axis and licence strings (each missing or unreadable one is left out). A key is
    read only if its stored size is small (a few KB; the hand pose: its frames' worth)."""
    extras: dict = {}
    with np.load(path, allow_pickle=False) as z:
        keys = set(z.files)

        def get(key, max_bytes=EXTRA_KEY_BYTES):
            try:
                if key not in keys or z.zip.getinfo(f"{key}.npy").file_size > max_bytes:
                    return None
                return z[key]
            except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile, zlib.error):
                return None  # an object array (never unpickled) or a damaged member

        extras["gender"] = text_value(get("gender"), 40)
        extras["betas"] = betas_value(get("betas")) if "betas" in keys else None
        extras["up"] = up_value(get("up_axis"))
        if HAND_POSE_KEY in keys:
            hands = get(HAND_POSE_KEY, EXTRA_KEY_BYTES + num_frames * 6 * 8)
            hands = np.asarray(hands) if hands is not None else np.zeros(0)
            if hands.shape != (num_frames, 6) or hands.dtype.kind not in "fiu":
                _fail(path, f"{HAND_POSE_KEY} has shape {hands.shape}, expected ({num_frames}, 6)")
            if not np.all(np.isfinite(hands)):
                _fail(path, f"{HAND_POSE_KEY} holds NaN or inf")
            extras["hands"] = hands.astype(np.float64).reshape(num_frames, 2, 3)
        for key in LICENCE_KEYS:
            text = text_value(get(key))
            if text:
                extras["licence" if key == "license" else key] = text
        if "surface_model_type" in keys:
            extras["surface_model_type"] = text_value(get("surface_model_type"), 40)
    return extras


def read_amass(path: str | Path, fps_in: float | None = None) -> SmplMotion:
    """An AMASS SMPL-H or SMPL-X npz (or one in their layouts) as an :class:`SmplMotion`."""
    path = Path(path)
    fps_in = check_fps_in(fps_in)
    aa, trans, stored_fps, kind = _read(path, fps_in)
    src_fps = source_rate(path, stored_fps, fps_in)
    extras = _read_extras(path, len(aa))
    if "hands" in extras:
        aa[:, NUM_SMPL_BODY_JOINTS:] = extras.pop("hands")
    meta = {k: v for k, v in extras.items() if k in ("licence", "attribution")}
    if extras.get("surface_model_type"):
        meta["surface_model_type"] = extras["surface_model_type"]
    return SmplMotion(
        aa, trans, src_fps, kind, str(path), extras.get("gender"), extras.get("betas"),
        extras.get("up"), meta,
    )  # fmt: skip


def aa_from_pose(where, pose: np.ndarray, name: str) -> np.ndarray:
    """A flat SMPL-family pose (T, 72 | 66 + more) -> (T, 24, 3) SMPL-order rotation vectors.

    72 numbers a frame is SMPL's own layout, hands included; SMPL-H (156), SMPL-X (165) and any
    other width of at least 66 give the 22 body joints, hands zero.
    """
    pose = np.asarray(pose)
    if pose.ndim == 3 and pose.shape[2] == 3:
        pose = pose.reshape(len(pose), -1)
    if pose.ndim != 2 or pose.shape[1] < 3 * NUM_SMPL_BODY_JOINTS:
        _fail(where, f"{name} has shape {pose.shape}, expected (T, 72) or (T, 156) axis-angle")
    if pose.dtype.kind not in "fiu":
        _fail(where, f"{name} is not numeric (dtype {pose.dtype})")
    joints = 24 if pose.shape[1] == 72 else NUM_SMPL_BODY_JOINTS
    aa = np.zeros((len(pose), 24, 3))
    aa[:, :joints] = pose[:, : 3 * joints].astype(np.float64).reshape(len(pose), joints, 3)
    return aa


def clip_from_smpl(
    motion: SmplMotion,
    name: str,
    fps: float | None = 30.0,
    start_s: float | None = None,
    end_s: float | None = None,
    up: str = "auto",
) -> Clip:
    """An :class:`SmplMotion` as a clip on our humanoid: cropped to ``start_s``..``end_s`` (s),
    resampled at ``fps`` (None: the source rate), turned z-up (``up``: "auto", "y", "z"; see
    :func:`polymimic.motion.upaxis.orient_z_up`) and put on the floor."""
    where = motion.source
    if len(motion.aa) < 2:
        _fail(where, f"needs at least 2 frames, got {len(motion.aa)}")
    bad = ~(np.isfinite(motion.aa).all(axis=(1, 2)) & np.isfinite(motion.trans).all(axis=1))
    if bad.any():
        frames = np.flatnonzero(bad)
        _fail(where, f"{len(frames)} frame(s) hold NaN or inf, first at frame {frames[0]}")
    out_fps = check_fps(motion.fps if fps is None else fps, str(where), "output frame rate")
    times = _sample_times(where, len(motion.aa), motion.fps, out_fps, start_s, end_s)
    quats, trans = _resample(motion.aa, motion.trans, motion.fps, times)
    qpos, up_info = orient_z_up(smpl_to_qpos(quats, trans), up, motion.up, where)
    meta = {
        "importer": "amass" if motion.model in ("smplh", "smplx") else "smpl",
        "amass_model": motion.model,
        "source_fps": motion.fps,
        "start_s": float(times[0]),
        "end_s": float(times[-1]),
        "amass_frame": "z-up world; body frames G_mj = G_smpl P^T, P=(z,x,y)",
        "up_axis": up_info,
        "pelvis_convention": PELVIS_CONVENTION,
        "gender": motion.gender,
        "betas": motion.betas,
        "skeleton": SKELETON_NOTE,
        **motion.meta,
    }
    return clip_from_qpos(name, qpos, out_fps, source=where, meta=meta)


def import_amass(
    path: str | Path,
    name: str | None = None,
    fps: float | None = 30.0,
    start_s: float | None = None,
    end_s: float | None = None,
    fps_in: float | None = None,
    up: str = "auto",
) -> Clip:
    """Read an AMASS SMPL-H or SMPL-X npz and return it as a clip on our humanoid.

    ``fps`` is the output frame rate (None keeps the source rate); ``start_s``/``end_s`` crop
    the source timeline (seconds); ``fps_in`` is the source rate of a file that stores none;
    ``up`` the source's up axis ("auto" detects it). The clip's lowest point touches the floor.
    """
    path = Path(path)
    return clip_from_smpl(read_amass(path, fps_in), name or path.stem, fps, start_s, end_s, up)


# --------------------------------------------------------------------------------------------
# export


def export_filename(clip_name: str, fmt: str = "amass") -> str:
    """The default file name of an export, one that AMASS's tools glob for the format."""
    if fmt not in EXPORT_SUFFIXES:
        raise UserError(f"unknown export format {fmt!r} (known: {', '.join(EXPORT_SUFFIXES)})")
    return f"{clip_name}{EXPORT_SUFFIXES[fmt]}"


def _common_arrays(clip: Clip, aa: np.ndarray) -> dict:
    T = clip.num_frames
    arrays = {
        "betas": np.zeros(NUM_BETAS),
        "gender": np.array("neutral"),
        "mocap_framerate": np.array(float(clip.fps)),
        "mocap_frame_rate": np.array(float(clip.fps)),
        HAND_POSE_KEY: aa[:, NUM_SMPL_BODY_JOINTS:].reshape(T, 6),
        "up_axis": np.array("z"),
        "pelvis_convention": np.array(PELVIS_CONVENTION),
    }
    for key in ("licence", "attribution"):
        if clip.meta.get(key):
            arrays[key] = np.array(str(clip.meta[key]))
    return arrays


def smplh_arrays(clip: Clip) -> dict[str, np.ndarray]:
    """The arrays of a clip's AMASS SMPL-H npz (``poses`` etc.; see the module docstring)."""
    aa, trans = qpos_to_smpl(clip.qpos)
    T = clip.num_frames
    poses = np.zeros((T, SMPLH_POSE_DIM))
    poses[:, : 3 * NUM_SMPL_BODY_JOINTS] = aa[:, :NUM_SMPL_BODY_JOINTS].reshape(T, -1)
    return {"poses": poses, "trans": trans, "dmpls": np.zeros((T, NUM_DMPLS)),
            **_common_arrays(clip, aa)}  # fmt: skip


def smplx_arrays(clip: Clip) -> dict[str, np.ndarray]:
    """The arrays of a clip's AMASS stage-ii SMPL-X npz (``root_orient``, ``pose_body``, ...)."""
    aa, trans = qpos_to_smpl(clip.qpos)
    T = clip.num_frames
    parts = {
        "root_orient": aa[:, 0],
        "pose_body": aa[:, 1:NUM_SMPL_BODY_JOINTS].reshape(T, 63),
        "pose_jaw": np.zeros((T, 3)),
        "pose_eye": np.zeros((T, 6)),
        "pose_hand": np.zeros((T, 90)),
    }
    return {
        **parts,
        "poses": np.concatenate(list(parts.values()), axis=1),  # MoSh++'s fullpose order
        "trans": trans,
        "surface_model_type": np.array("smplx"),
        **_common_arrays(clip, aa),
    }


def export_amass(clip: Clip, path: str | Path, fmt: str = "amass") -> Path:
    """Write a clip as an AMASS SMPL-H (``fmt="amass"``) or stage-ii SMPL-X
    (``"amass-smplx"``) npz, atomically. Neutral gender, zero betas: the shape it was made on."""
    builders = {"amass": smplh_arrays, "amass-smplx": smplx_arrays}
    if fmt not in builders:
        raise UserError(f"unknown export format {fmt!r} (known: {', '.join(builders)})")
    path = Path(path)
    arrays = builders[fmt](clip)

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    atomic_write(path, write)
    return path
