"""Quality figures of clips: plausible as a motion of our humanoid, and faithful to the source.

``polymimic motions check`` takes dataset clip names, clip files, source files (BVH, AMASS
npz, SMPL pickles: imported in memory first) and folders of them (:func:`check_paths`).

Plausibility (every clip; :data:`PLAUSIBILITY_GOALS`), from the clip alone:

- ``penetration_cm`` (below) and ``float_cm``: the largest height of the clip's lowest
  geometry point above the floor that lasts :data:`SUSTAIN_S` (a jump's flight does not, a
  clip read with the wrong up axis climbing into the air does);
- ``support_m``: the horizontal distance from the pelvis to the nearest body resting on the
  floor (lowest point within :data:`FLOOR_CONTACT_M`), its largest value lasting
  :data:`SUSTAIN_S` over the frames with floor contact: is the pelvis over the feet (or over
  whatever it lies, kneels or sits on);
- ``max_pelvis_speed_m_s`` / ``max_body_speed_m_s``: the fastest pelvis and any body origin,
  against the limits of a human body (sprinting pelvis; a throwing hand).

Fidelity (clips whose BVH source is known: the dataset's clips and BVH files): the raw BVH is
read again with the same crop and frame rate, levelled and scaled to SMPL size exactly as the
retargeting does (:func:`polymimic.motion.retarget.scale_source`), and compared frame by frame:

- ``penetration_cm``: deepest point of any body geometry below the floor, over all frames;
- ``skate_cm_s``: mean horizontal speed of the retargeted foot bodies (L/R ankle and toe) on
  the frames where the matching SOURCE foot point is planted (within 2 cm of its lowest height
  and slower than 20 cm/s), pooled over the four points; ``source_skate_cm_s`` is the same
  figure for the scaled source itself on the same frames;
- ``plant_height_cm``: mean height of those foot bodies' lowest geometry point on the same
  frames (0 means planted on the floor; reported, no goal);
- ``kp_feet_cm`` / ``kp_hands_cm`` / ``kp_head_cm``: mean distance of the keypoint bodies
  (``humanoid.KEYPOINT_BODIES``) from the scaled source joints they map to;
- ``max_jump_deg``: largest change between consecutive frames of any hinge angle or of the root
  orientation.

Goals (:data:`GOALS`): penetration <= 1 cm; skating <= source's own + 1 cm/s; each keypoint
group <= 5 cm; no jump over 30 degrees.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from polymimic import humanoid
from polymimic.dataset import clip_file, load_spec
from polymimic.errors import UserError
from polymimic.motion.bvh import load_bvh_motion
from polymimic.motion.clip import Clip, forward_kinematics, load_clip
from polymimic.motion.importer import SUFFIXES, expand_sources, import_clips
from polymimic.motion.retarget import FOOT_POINTS, scale_source
from polymimic.rotations import quat_angle_between

GOALS = {
    "penetration_cm": 1.0,  # at most
    "skate_excess_cm_s": 1.0,  # at most, above the source's own skating
    "keypoint_cm": 5.0,  # at most, each of feet, hands, head
    "jump_deg": 30.0,  # at most
}
PLAUSIBILITY_GOALS = {
    "float_cm": 5.0,  # at most, lasting SUSTAIN_S
    "support_m": 0.6,  # at most, lasting SUSTAIN_S
    "pelvis_speed_m_s": 10.0,  # at most (a sprinter's pelvis: ~10-12 m/s)
    "body_speed_m_s": 25.0,  # at most (a thrower's hand: ~20 m/s)
}
SUSTAIN_S = 0.5
FLOOR_CONTACT_M = 0.05

# Keypoint body -> source joint it is measured against.
KEYPOINT_SOURCE = {
    "L_Ankle": "LeftFoot", "R_Ankle": "RightFoot", "L_Toe": "LeftToeBase",
    "R_Toe": "RightToeBase", "L_Hand": "LeftHand_End", "R_Hand": "RightHand_End",
    "Head": "Head",
}  # fmt: skip
assert set(KEYPOINT_SOURCE) == set(humanoid.KEYPOINT_BODIES)
KEYPOINT_GROUPS = {
    "feet": ("L_Ankle", "R_Ankle", "L_Toe", "R_Toe"),
    "hands": ("L_Hand", "R_Hand"),
    "head": ("Head",),
}


def horizontal_speed(points: np.ndarray, fps: float) -> np.ndarray:
    """(T, ..., 3) positions -> (T, ...) horizontal speed, central differences [m/s]."""
    vel = np.gradient(points[..., :2], 1.0 / fps, axis=0)
    return np.linalg.norm(vel, axis=-1)


def max_jump(qpos: np.ndarray) -> tuple[float, str, int]:
    """Largest consecutive-frame change (deg) over hinge angles and root rotation.

    Returns (degrees, what: a hinge name or "root", frame index t of the step t -> t+1).
    """
    hinge = np.degrees(np.abs(np.diff(qpos[:, 7:], axis=0)))
    q = qpos[:, 3:7] / np.linalg.norm(qpos[:, 3:7], axis=-1, keepdims=True)
    root = np.degrees(quat_angle_between(q[1:], q[:-1]))
    if len(root) == 0:
        return 0.0, "-", 0
    t_h, j_h = np.unravel_index(np.argmax(hinge), hinge.shape)
    t_r = int(np.argmax(root))
    if root[t_r] >= hinge[t_h, j_h]:
        return float(root[t_r]), "root", t_r
    return float(hinge[t_h, j_h]), humanoid.JOINT_NAMES[j_h], int(t_h)


def sustained_max(values: np.ndarray, fps: float, seconds: float = SUSTAIN_S) -> float:
    """The largest value that (T,) values keep for ``seconds``: the max over windows of that
    length of the window's min. NaN frames are left out; 0 where no window has a value."""
    width = max(1, min(len(values), int(round(seconds * fps))))
    windows = sliding_window_view(np.where(np.isnan(values), np.inf, values), width)
    lows = windows.min(axis=-1)
    lows = lows[np.isfinite(lows)]
    return float(lows.max()) if len(lows) else 0.0


def plausibility(clip: Clip, lowest: np.ndarray) -> dict:
    """The plausibility figures of a clip (see the module docstring); ``lowest`` (T, 24) is
    the lowest point of each body's geometry per frame."""
    gap = lowest.min(axis=1)
    resting = lowest < FLOOR_CONTACT_M
    pelvis = clip.body_pos[:, humanoid.BODY_INDEX["Pelvis"], None, :2]
    dist = np.linalg.norm(clip.body_pos[..., :2] - pelvis, axis=-1)
    support = np.where(resting, dist, np.inf).min(axis=1)
    support[~np.isfinite(support)] = np.nan  # no floor contact: a flight phase
    speed = np.linalg.norm(clip.body_lin_vel, axis=-1)
    return {
        "float_cm": round(sustained_max(gap, clip.fps) * 100, 3),
        "support_m": round(sustained_max(support, clip.fps), 3),
        "max_pelvis_speed_m_s": round(float(speed[:, humanoid.BODY_INDEX["Pelvis"]].max()), 3),
        "max_body_speed_m_s": round(float(speed.max()), 3),
    }


def check_clip(
    clip: Clip,
    scaled=None,
    model: mujoco.MjModel | None = None,
) -> dict:
    """Figures and goal verdicts of one clip; ``scaled`` is its source from
    :func:`polymimic.motion.retarget.scale_source` (None: only the source-free figures)."""
    model = model or humanoid.load_model()
    *_, lowest = forward_kinematics(model, clip.qpos)  # (T, 24) lowest z of each body's geom
    row: dict = {"name": clip.name, "frames": clip.num_frames}
    row["penetration_cm"] = round(float(max(0.0, -lowest.min()) * 100), 3)
    row.update(plausibility(clip, lowest))
    jump, where, t = max_jump(clip.qpos)
    row["max_jump_deg"] = round(jump, 3)
    row["max_jump_at"] = f"{where} frame {t}"
    up = clip.meta.get("up_axis")
    if isinstance(up, dict) and "source_up" in up:
        row["source_up"] = f"{up['source_up']} ({up.get('how', '')})"
    pg = PLAUSIBILITY_GOALS
    goals = {
        "penetration": row["penetration_cm"] <= GOALS["penetration_cm"],
        "floating": row["float_cm"] <= pg["float_cm"],
        "support": row["support_m"] <= pg["support_m"],
        "speed": row["max_pelvis_speed_m_s"] <= pg["pelvis_speed_m_s"]
        and row["max_body_speed_m_s"] <= pg["body_speed_m_s"],
        "jumps": row["max_jump_deg"] <= GOALS["jump_deg"],
    }
    if scaled is not None:
        if len(scaled.positions) != clip.num_frames:
            raise UserError(
                f"{clip.name}: clip has {clip.num_frames} frames but its source gives "
                f"{len(scaled.positions)}; re-import it (`polymimic motions import`)"
            )

        body = [humanoid.BODY_INDEX[b] for b, _ in FOOT_POINTS]
        src = [scaled.names.index(j) for _, j in FOOT_POINTS]
        planted = scaled.planted
        ours = horizontal_speed(clip.body_pos[:, body], clip.fps)
        theirs = horizontal_speed(scaled.positions[:, src], clip.fps)
        n = int(planted.sum())
        skate = float(ours[planted].mean() * 100) if n else 0.0
        src_skate = float(theirs[planted].mean() * 100) if n else 0.0
        row["planted_frames"] = n
        row["skate_cm_s"] = round(skate, 3)
        row["source_skate_cm_s"] = round(src_skate, 3)
        row["plant_height_cm"] = round(float(lowest[:, body][planted].mean() * 100), 3) if n else 0
        errs = {}
        for group, bodies in KEYPOINT_GROUPS.items():
            d = [
                np.linalg.norm(
                    clip.body_pos[:, humanoid.BODY_INDEX[b]] - scaled.joint(KEYPOINT_SOURCE[b]),
                    axis=-1,
                )
                for b in bodies
            ]
            errs[group] = float(np.mean(d) * 100)
            row[f"kp_{group}_cm"] = round(errs[group], 3)
        goals["skating"] = skate <= src_skate + GOALS["skate_excess_cm_s"]
        goals["keypoints"] = all(e <= GOALS["keypoint_cm"] for e in errs.values())
    row["goals"] = goals
    row["ok"] = bool(all(goals.values()))
    return row


def source_for(spec_source: Path, fps: float, start_s=None, end_s=None):
    """The scaled source of a BVH file, read with the same crop and frame rate."""

    motion = load_bvh_motion(spec_source, fps=fps, start_s=start_s, end_s=end_s)
    return scale_source(motion)


def _check_spec(spec, model) -> dict:
    """The row of one dataset clip: its clip file against its spec's source."""
    path = clip_file(spec)
    try:
        clip = load_clip(path)
        scaled = None
        if spec.source.suffix.lower() == ".bvh":
            scaled = source_for(spec.source, clip.fps, spec.start_s, spec.end_s)
        return check_clip(clip, scaled, model)
    except UserError as e:
        return {"name": spec.name, "error": str(e), "ok": False}


def check_shipped(names: list[str] | None = None) -> list[dict]:
    """One row per clip of the dataset spec (or the named ones); every row has "ok".

    A clip that cannot be checked (not imported, source unreadable, frame count differing from
    its source) gets a row with "error" and ok False. Sources other than BVH get the
    plausibility and source-free figures only.
    """

    specs, _ = load_spec()
    known = [s.name for s in specs]
    if names:
        unknown = [n for n in names if n not in known]
        if unknown:
            raise UserError(
                f"clip(s) {', '.join(unknown)} not in the dataset spec (known: {', '.join(known)})"
            )
        specs = [s for s in specs if s.name in names]
    model = humanoid.load_model()
    return [_check_spec(spec, model) for spec in specs]


def _is_clip_file(path: Path) -> bool:
    try:
        with np.load(path, allow_pickle=False) as z:
            return "meta_json" in z.files
    except (ValueError, OSError, EOFError):
        return False


def _check_file(path: Path, model, fps: float, up: str, fps_in) -> list[dict]:
    """Rows of one file: a clip file as it is, a source file as it imports (with its BVH
    source's fidelity figures)."""
    try:
        if path.suffix.lower() == ".npz" and _is_clip_file(path):
            rows = [check_clip(load_clip(path), None, model)]
        else:
            clips = import_clips(path, fps=fps, fps_in=fps_in, up=up)
            scaled = source_for(path, fps) if path.suffix.lower() == ".bvh" else None
            rows = [check_clip(c, scaled, model) for c in clips]
    except UserError as e:
        rows = [{"name": path.stem, "error": str(e), "ok": False}]
    for row in rows:
        row["path"] = str(path)
    return rows


def check_paths(
    targets: list[str], fps: float = 30.0, up: str = "auto", fps_in: float | None = None
) -> list[dict]:
    """Rows for dataset clip names, clip files, source files (imported in memory at ``fps``
    with ``up`` / ``fps_in`` as `motions import` would) and folders of them (no targets: the
    whole dataset). A path that does not exist and is no dataset name is refused."""
    if not targets:
        return check_shipped()
    model = humanoid.load_model()
    specs = {s.name: s for s in load_spec()[0]}
    rows = []
    for target in targets:
        p = Path(target)
        if not p.exists() and target in specs:
            rows.append(_check_spec(specs[target], model))
            continue
        if not p.exists():
            raise UserError(
                f"{target}: neither a file or folder nor a clip of the dataset spec "
                f"(known: {', '.join(specs)})"
            )
        for f in expand_sources([p], SUFFIXES):
            rows.extend(_check_file(f, model, fps, up, fps_in))
    return rows


_COLUMNS = (
    # header, key, format, goal key (a failing verdict gets a '!')
    ("clip", "name", "{}", None),
    ("frames", "frames", "{}", None),
    ("src up", "source_up", "{:.1}", None),
    ("pen cm", "penetration_cm", "{:.2f}", "penetration"),
    ("float cm", "float_cm", "{:.1f}", "floating"),
    ("support m", "support_m", "{:.2f}", "support"),
    ("pelvis m/s", "max_pelvis_speed_m_s", "{:.1f}", "speed"),
    ("body m/s", "max_body_speed_m_s", "{:.1f}", "speed"),
    ("skate cm/s", "skate_cm_s", "{:.2f}", "skating"),
    ("src skate", "source_skate_cm_s", "{:.2f}", None),
    ("plant h cm", "plant_height_cm", "{:.2f}", None),
    ("kp feet", "kp_feet_cm", "{:.2f}", "keypoints"),
    ("kp hands", "kp_hands_cm", "{:.2f}", "keypoints"),
    ("kp head", "kp_head_cm", "{:.2f}", "keypoints"),
    ("jump deg", "max_jump_deg", "{:.1f}", "jumps"),
    ("ok", "ok", "{}", None),
)


def format_table(rows: list[dict]) -> str:
    """An aligned text table of check rows; a '!' marks a figure that misses its goal."""
    table = [[h for h, *_ in _COLUMNS]]
    notes = []
    for r in rows:
        if "error" in r:
            table.append([r["name"]] + ["-"] * (len(_COLUMNS) - 2) + ["False"])
            notes.append(f"{r['name']}: {r['error']}")
            continue
        line = []
        for _, key, fmt, goal in _COLUMNS:
            v = r.get(key)
            text = "-" if v is None else fmt.format(v)
            if goal is not None and r.get("goals", {}).get(goal) is False:
                text += "!"
            line.append(text)
        table.append(line)
    widths = [max(len(row[i]) for row in table) for i in range(len(_COLUMNS))]
    out = []
    for k, row in enumerate(table):
        pairs = enumerate(zip(row, widths, strict=True))
        cells = [c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in pairs]
        out.append("  ".join(cells))
        if k == 0:
            out.append("  ".join("-" * w for w in widths))
    pg = PLAUSIBILITY_GOALS
    goals = (
        f"plausibility goals: penetration <= {GOALS['penetration_cm']:g} cm, floating <= "
        f"{pg['float_cm']:g} cm and pelvis-to-support <= {pg['support_m']:g} m (each lasting "
        f"{SUSTAIN_S:g} s), pelvis <= {pg['pelvis_speed_m_s']:g} m/s, bodies <= "
        f"{pg['body_speed_m_s']:g} m/s, jumps <= {GOALS['jump_deg']:g} deg\n"
        f"fidelity goals (BVH sources): skating <= source + {GOALS['skate_excess_cm_s']:g} "
        f"cm/s, keypoints <= {GOALS['keypoint_cm']:g} cm"
    )
    return "\n".join(out + [goals] + notes)
