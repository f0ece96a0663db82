"""Checkpoints: one file per save, written atomically, loadable with ``weights_only=True``.

A checkpoint holds only tensors, numbers, strings and lists/dicts of them (no pickled objects):
the actor and critic weights with their observation normalisers, the optimiser state, the
resolved config (JSON), the clip list, the observation layout and a signature of the humanoid
model, so that a checkpoint made for another humanoid or observation layout is refused.

The humanoid signature hashes the compiled model's numbers (masses, inertias, body and joint
frames, joint ranges, geoms, actuators, contact exclusions), rounded, not its MJCF text: a
reformatted MJCF keeps every checkpoint, a changed body refuses them.
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import mujoco
import numpy as np
import torch

from polymimic import humanoid
from polymimic.errors import UserError
from polymimic.utils import atomic_write

FORMAT = "polymimic-checkpoint/1"


# The compiled model's arrays that define the body and its actuation (none depends on the
# timestep); floats rounded to 1e-6 so that float noise of another build cannot change them.
_SIGNATURE_FIELDS = (
    "body_parentid", "body_pos", "body_quat", "body_ipos", "body_iquat", "body_mass",
    "body_inertia", "jnt_type", "jnt_bodyid", "jnt_pos", "jnt_axis", "jnt_range",
    "jnt_limited", "jnt_stiffness", "dof_armature", "dof_damping", "dof_frictionloss",
    "geom_type", "geom_bodyid", "geom_size", "geom_pos", "geom_quat", "geom_contype",
    "geom_conaffinity", "geom_condim", "geom_friction", "geom_margin", "actuator_trntype",
    "actuator_trnid", "actuator_dyntype", "actuator_gaintype", "actuator_biastype",
    "actuator_gainprm", "actuator_biasprm", "actuator_forcerange", "actuator_ctrlrange",
    "exclude_signature",
)  # fmt: skip

# Checkpoints written before the numeric signature carry a hash of the MJCF text. Each such hash
# maps to the numeric signature of the model it was made for and is accepted only while the
# current model still has that signature (every committed checkpoint has the first one).
LEGACY_SIGNATURES = {
    "0f5cbad72e026009": "48c00f05df0faacc",  # sha256(build_mjcf())[:16] before this change
}


def model_signature(model: mujoco.MjModel) -> str:
    """Hash of a compiled model's body, joint, geom and actuator numbers (and body/joint names)."""
    h = hashlib.sha256()
    names = [model.body(i).name for i in range(model.nbody)]
    names += [model.joint(i).name for i in range(model.njnt)]
    h.update("\n".join(names).encode())
    for name in _SIGNATURE_FIELDS:
        a = np.asarray(getattr(model, name))
        if a.dtype.kind == "f":
            a = np.round(a.astype(np.float64), 6) + 0.0  # + 0.0: no negative zeros
        h.update(f"{name}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


@functools.cache
def humanoid_signature() -> str:
    """The signature of this code's humanoid (see :func:`model_signature`)."""
    return model_signature(humanoid.load_model())


def signature_matches(stored: str | None) -> bool:
    """Whether a checkpoint's humanoid signature (numeric or legacy text) is this humanoid's."""
    current = humanoid_signature()
    return stored == current or LEGACY_SIGNATURES.get(str(stored)) == current


def save_checkpoint(path: str | Path, payload: dict, half: bool = False) -> Path:
    """Write payload (+ format fields) to path atomically. ``half`` stores float weights as fp16."""
    path = Path(path)
    data = dict(payload)
    data["format"] = FORMAT
    data["humanoid"] = humanoid_signature()
    for key in ("config", "obs_layout"):
        if key in data and not isinstance(data[key], str):
            data[key] = json.dumps(data[key])
    if half:
        for key in ("actor", "critic"):
            if key in data:
                data[key] = {
                    k: v.half() if v.is_floating_point() and v.dtype == torch.float32 else v
                    for k, v in data[key].items()
                }
    atomic_write(path, lambda tmp: torch.save(data, tmp))
    return path


def load_checkpoint(path: str | Path) -> dict:
    """Load and validate; raises UserError naming the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such checkpoint")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, corrupt, or not a torch file
        raise UserError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise UserError(f"{path}: not a polymimic checkpoint (format {data.get('format')!r})")
    if not signature_matches(data.get("humanoid")):
        raise UserError(f"{path}: checkpoint was trained on a different humanoid model")
    for key in ("actor", "critic"):
        if key in data:
            data[key] = {
                k: v.float() if v.dtype == torch.float16 else v for k, v in data[key].items()
            }
    for key in ("config", "obs_layout"):
        if isinstance(data.get(key), str):
            data[key] = json.loads(data[key])
    return data


def check_obs_layout(layout: dict | None, expected: dict, what: str, against: str) -> None:
    """The one observation-layout check: a one-line UserError unless ``layout`` (of ``what``,
    e.g. a checkpoint path) equals ``expected`` (of ``against``, e.g. "this environment")."""
    if layout != expected:
        raise UserError(
            f"{what}: incompatible observation layouts ({summarize_layout(layout)}; "
            f"{against}: {summarize_layout(expected)})"
        )


def summarize_layout(layout: dict | None) -> str:
    if not layout:
        return "none"
    return ", ".join(f"{k}={v}" for k, v in layout.items() if not isinstance(v, (list, dict)))


def slim_checkpoint(src: str | Path, dst: str | Path) -> Path:
    """A small release copy of a checkpoint: the actor (fp32) and its metadata, no optimiser,
    critic or RNG state. It evaluates, distils and fine-tunes like the original."""
    data = load_checkpoint(src)
    keep = (
        "kind",
        "config",
        "clips",
        "obs_layout",
        "sim",
        "iteration",
        "samples",
        "wall_s",
        "best",
    )
    payload = {k: data[k] for k in keep if k in data}
    payload["actor"] = data["actor"]
    payload["source_checkpoint"] = str(src)
    # fp32: fp16 weights moved the walk expert from 0.054 to 0.089 m gt_err (closed loop)
    return save_checkpoint(dst, payload)
