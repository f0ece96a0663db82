"""Checkpoints: one file per save, written atomically, loadable with ``weights_only=True``.

A checkpoint holds only tensors, numbers, strings and lists/dicts of them (no pickled objects):
the actor and critic weights with their observation normalisers, the optimiser state, the
resolved config (JSON), the clip list, the observation layout and a signature of the humanoid
model, so that a checkpoint made for another humanoid or observation layout is refused.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from polymimic import humanoid
from polymimic.errors import UserError
from polymimic.utils import atomic_write

FORMAT = "polymimic-checkpoint/1"


def humanoid_signature() -> str:
    """Hash of the humanoid's MJCF at the default timestep; changes if the body changes."""
    return hashlib.sha256(humanoid.build_mjcf().encode()).hexdigest()[:16]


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


def load_checkpoint(path: str | Path, obs_layout: dict | None = None) -> dict:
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
    if data.get("humanoid") != humanoid_signature():
        raise UserError(f"{path}: checkpoint was trained on a different humanoid model")
    for key in ("actor", "critic"):
        if key in data:
            data[key] = {
                k: v.float() if v.dtype == torch.float16 else v for k, v in data[key].items()
            }
    for key in ("config", "obs_layout"):
        if isinstance(data.get(key), str):
            data[key] = json.loads(data[key])
    if obs_layout is not None and data.get("obs_layout") != obs_layout:
        raise UserError(
            f"{path}: observation layout differs from this environment's "
            f"(checkpoint {summarize_layout(data.get('obs_layout'))}, "
            f"env {summarize_layout(obs_layout)})"
        )
    return data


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
