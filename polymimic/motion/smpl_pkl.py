"""SMPL motion pickles: PHC / SMPLSim motion files and MoSh++ output, read as :class:`SmplMotion`.

Layouts (facts from PHC's ``scripts/data_process/convert_amass_data.py`` and SMPLSim's
``motion_lib_smpl.py``, MoSh++'s ``chmosh.py`` / ``mosh_head.py``; not their code):

- **PHC / SMPLSim** (``joblib.dump``, often zlib-compressed): a dict of motions by name, or one
  motion. A motion: ``pose_aa`` (T, 72) SMPL-order rotation vectors (or (T, 156) SMPL-H),
  ``trans_orig`` or ``trans`` (SMPL trans: pelvis = trans + J0) and/or ``root_trans_offset``
  (the pelvis itself, trans + J0), ``fps``, ``beta`` or ``betas``, ``gender``. The world is
  AMASS's z-up; ``pose_quat_global`` is ignored (``pose_aa`` is the same motion).
- **MoSh++ stage-ii** (``pickle.dump``): ``fullpose`` (T, 165 SMPL-X | 156 SMPL-H | 72 SMPL),
  ``trans``, ``betas``, ``stageii_debug_details``: ``mocap_frame_rate`` and ``cfg``:
  ``surface_model``: ``gender``, ``type``. The legacy layout: ``pose_est_fullposes``,
  ``pose_est_trans``, ``mocap_framerate``, ``shape_est_betas``, ``ps``: ``gender``,
  ``fitting_model``. Its world is the mocap system's (z-up or y-up: detected on import).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from polymimic.errors import UserError
from polymimic.motion.amass import (
    LICENCE_KEYS,
    PELVIS_TEMPLATE,
    SmplMotion,
    aa_from_pose,
    betas_value,
    check_fps_in,
    source_rate,
    text_value,
    up_value,
)
from polymimic.motion.pickles import load_pickle

PHC_GENDERS = {0: "neutral", 1: "male", 2: "female"}  # SMPLSim's GENDER2NUM, inverted


def _fail(where, problem: str):
    raise UserError(f"{where}: {problem}")


def _array(where, value, name: str, width: int | None = None) -> np.ndarray:
    a = np.asarray(value) if isinstance(value, (np.ndarray, list, tuple)) else None
    if a is None or a.dtype.kind not in "fiu" or a.ndim != 2:
        shape = getattr(a, "shape", type(value).__name__)
        _fail(where, f"{name} must be a numeric (T, {width or 'N'}) array, got {shape}")
    if width is not None and a.shape[1] != width:
        _fail(where, f"{name} has shape {a.shape}, expected (T, {width})")
    return a.astype(np.float64)


def _rate(value) -> float | None:
    try:
        rate = float(np.asarray(value, dtype=np.float64).reshape(-1)[0])
    except (TypeError, ValueError, IndexError):
        return None
    return rate if np.isfinite(rate) and rate > 0 else None


def _stored_rate(where, d: dict, key: str) -> float | None:
    if key not in d:
        return None
    rate = _rate(d[key])
    if rate is None:
        _fail(where, f"{key} must be one number > 0, got {text_value(d[key], 60)!r}")
    return rate


def _gender(value) -> str | None:
    if isinstance(value, (int, np.integer)) or (
        isinstance(value, np.ndarray) and value.size == 1 and value.dtype.kind in "iu"
    ):
        return PHC_GENDERS.get(int(np.asarray(value).reshape(-1)[0]), str(value))
    return text_value(value, 40)


def _licence(d: dict) -> dict:
    found = {}
    for key in LICENCE_KEYS:
        text = text_value(d.get(key))
        if text:
            found["licence" if key == "license" else key] = text
    return found


def _pose_width(pose) -> int:
    """Numbers a frame of a (T, N) or (T, J, 3) pose."""
    shape = np.shape(pose)
    return int(np.prod(shape[1:])) if len(shape) > 1 else 0


def is_phc_motion(d) -> bool:
    return isinstance(d, dict) and "pose_aa" in d


def is_mosh(d) -> bool:
    return isinstance(d, dict) and ("fullpose" in d or "pose_est_fullposes" in d)


def phc_motion(where, d: dict, fps_in: float | None) -> SmplMotion:
    """One PHC / SMPLSim motion dict -> SmplMotion."""
    aa = aa_from_pose(where, d["pose_aa"], "pose_aa")
    meta = {"pickle_layout": "phc"}
    for key in ("trans_orig", "trans"):
        if key in d:
            trans = _array(where, d[key], key, 3)
            meta["trans_key"] = f"{key} (SMPL trans: pelvis = trans + J0)"
            break
    else:
        if "root_trans_offset" not in d:
            _fail(where, "no translation: expected trans_orig, trans or root_trans_offset")
        trans = _array(where, d["root_trans_offset"], "root_trans_offset", 3) - PELVIS_TEMPLATE
        meta["trans_key"] = "root_trans_offset (the pelvis: trans = root_trans_offset - J0)"
    if len(trans) != len(aa):
        _fail(where, f"pose_aa has {len(aa)} frames but the translation {len(trans)}")
    fps = source_rate(where, _stored_rate(where, d, "fps"), fps_in)
    betas = next((betas_value(d[k]) for k in ("beta", "betas") if k in d), None)
    gender = _gender(d["gender"]) if "gender" in d else None
    model = "smplh" if _pose_width(d["pose_aa"]) == 156 else "smpl"
    up = up_value(d.get("up_axis"))
    return SmplMotion(aa, trans, fps, model, str(where), gender, betas, up, {**meta, **_licence(d)})


def mosh_motion(where, d: dict, fps_in: float | None) -> SmplMotion:
    """A MoSh++ stage-ii pickle (current or legacy layout) -> SmplMotion."""
    legacy = "fullpose" not in d
    pose_key, trans_key = (
        ("pose_est_fullposes", "pose_est_trans") if legacy else ("fullpose", "trans")
    )
    if trans_key not in d:
        _fail(where, f"MoSh++ pickle without '{trans_key}'")
    aa = aa_from_pose(where, d[pose_key], pose_key)
    trans = _array(where, d[trans_key], trans_key, 3)
    if len(trans) != len(aa):
        _fail(where, f"{pose_key} has {len(aa)} frames but {trans_key} {len(trans)}")
    if legacy:
        settings = d.get("ps") if isinstance(d.get("ps"), dict) else {}
        stored = _stored_rate(where, d, "mocap_framerate")
        gender, model = settings.get("gender"), settings.get("fitting_model")
        betas = betas_value(d["shape_est_betas"]) if "shape_est_betas" in d else None
    else:
        details = d.get("stageii_debug_details")
        details = details if isinstance(details, dict) else {}
        stored = _stored_rate(where, details, "mocap_frame_rate")
        cfg = details.get("cfg") if isinstance(details.get("cfg"), dict) else {}
        surface = cfg.get("surface_model") if isinstance(cfg.get("surface_model"), dict) else {}
        gender, model = surface.get("gender"), surface.get("type")
        betas = betas_value(d["betas"]) if "betas" in d else None
    width = _pose_width(d[pose_key])
    model = text_value(model, 20) or {165: "smplx", 156: "smplh", 72: "smpl"}.get(width, "smpl")
    fps = source_rate(where, stored, fps_in)
    meta = {"pickle_layout": "mosh++ legacy" if legacy else "mosh++", **_licence(d)}
    return SmplMotion(aa, trans, fps, model, str(where), _gender(gender), betas, None, meta)


def clip_name(key: str) -> str:
    """A motion's key in a multi-motion pickle -> a clip name (file-name safe)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(key)).strip("._") or "motion"


def read_pkl(path: str | Path, fps_in: float | None = None) -> list[tuple[str, SmplMotion]]:
    """(clip name, motion) for each motion of a PHC / SMPLSim or MoSh++ pickle. A file holding
    one motion names it after the file; several are named after their keys."""
    path = Path(path)
    fps_in = check_fps_in(fps_in)
    data = load_pickle(path)
    if is_mosh(data):
        return [(path.stem, mosh_motion(path, data, fps_in))]
    if is_phc_motion(data):
        return [(path.stem, phc_motion(path, data, fps_in))]
    if isinstance(data, dict) and data and all(is_phc_motion(v) for v in data.values()):
        if len(data) == 1:
            ((key, d),) = data.items()
            return [(path.stem, phc_motion(f"{path} [{key}]", d, fps_in))]
        return [(clip_name(k), phc_motion(f"{path} [{k}]", d, fps_in)) for k, d in data.items()]
    keys = sorted(map(str, data))[:12] if isinstance(data, dict) else type(data).__name__
    raise UserError(
        f"{path}: not a PHC/SMPLSim motion pickle (pose_aa + trans) nor a MoSh++ one "
        f"(fullpose + trans); it holds {keys}"
    )
