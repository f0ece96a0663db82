"""Checkpoints: one file per save, written atomically, loadable with ``weights_only=True``.

A checkpoint holds only tensors, numbers, strings and lists/dicts of them (no pickled objects):
the actor and critic weights with their observation normalisers, the optimiser state, the
resolved config (JSON), the clip list, the observation layout and a signature of the humanoid
model, so that a checkpoint made for another humanoid or observation layout is refused.

Every save also stores a content checksum (sha256 over the tensors' bytes and the other
entries, in a fixed order) that :func:`load_checkpoint` verifies, so a file changed after it was
written (flipped bits) is refused; files written before the checksum (the committed models) have
none and are checked by structure alone. Every structural problem (the top level, a missing or
mistyped entry, non-JSON metadata, NaN/inf tensors, a negative normaliser statistic) is refused
in one line naming the file, before any environment is built.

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
from polymimic.dataset import released_digest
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


CHECKSUM_KEY = "checksum"

# The entries a checkpoint may hold and their types (others are kept, unchecked). The JSON
# entries are stored as text, decoded by load_checkpoint (config, obs_layout) or by their
# readers (best, distill_config).
_REQUIRED = ("config", "obs_layout", "actor")
_ENTRY_TYPES: dict[str, tuple[type, ...]] = {
    "format": (str,),
    "humanoid": (str,),
    CHECKSUM_KEY: (str,),
    "config": (str, dict),
    "obs_layout": (str, dict),
    "distill_config": (str,),
    "best": (str,),
    "actor": (dict,),
    "critic": (dict,),
    "ppo": (dict,),
    "opt": (dict,),
    "kind": (str,),
    "clips": (list,),
    "sim": (dict,),
    "iteration": (int,),
    "samples": (int,),
    "wall_s": (int, float),
    "rng": (torch.Tensor,),
    "cuda_rng": (torch.Tensor,),
    "source_checkpoint": (str,),
    "init_checkpoint": (str,),
}
_JSON_ENTRIES = ("config", "obs_layout", "distill_config", "best")  # JSON objects ("" for best)
_STATE_DICTS = ("actor", "critic")  # name -> tensor, every one floating point
_STATISTICS = ("var", "count")  # a normaliser's running variance and count: never negative


def finite(t: torch.Tensor) -> torch.Tensor:
    """A 0-dim bool tensor: whether ``t`` holds no NaN or inf (via aminmax, through which NaN
    propagates: on CPU about 100x faster than ``isfinite(t).all()``)."""
    if t.numel() == 0 or not t.is_floating_point():
        return torch.ones((), dtype=torch.bool, device=t.device)
    lo, hi = torch.aminmax(t.detach())
    return torch.isfinite(lo) & torch.isfinite(hi)


def content_checksum(data: dict) -> str:
    """sha256 over every entry but the checksum itself, keys in sorted order: each tensor's
    dtype, shape and bytes, each other value's type and text."""
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in data.items() if k != CHECKSUM_KEY})
    return h.hexdigest()


def _feed(h, obj) -> None:
    if isinstance(obj, torch.Tensor):
        flat = obj.detach().cpu().contiguous().reshape(-1)
        h.update(f"T{flat.dtype}{tuple(obj.shape)}:".encode())
        h.update(flat.view(torch.uint8).numpy())
    elif isinstance(obj, dict):
        h.update(f"D{len(obj)}:".encode())
        for k in sorted(obj, key=lambda k: (type(k).__name__, str(k))):
            _feed(h, k)
            _feed(h, obj[k])
    elif isinstance(obj, list | tuple):
        h.update(f"L{len(obj)}:".encode())
        for v in obj:
            _feed(h, v)
    else:  # str, numbers, None, bools, dtypes
        text = obj if isinstance(obj, str) else repr(obj)
        b = text.encode("utf-8", "surrogatepass")
        h.update(f"{type(obj).__name__}{len(b)}:".encode())
        h.update(b)


def _short(value, n: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def _json_object(value, allow_empty: bool):
    """(decoded dict, None) or (None, what is wrong) for a JSON entry (text or dict)."""
    if isinstance(value, dict):
        return value, None
    if allow_empty and value == "":
        return {}, None
    try:
        out = json.loads(value)
    except (ValueError, RecursionError) as e:
        return None, f"not JSON ({str(e).splitlines()[0][:80]})"
    if not isinstance(out, dict):
        return None, f"a JSON {type(out).__name__}, not an object"
    return out, None


def _tensors(obj, where: str, depth: int = 0):
    """(where, key, tensor) for every tensor in a nested dict/list (where="" at the top
    level), where like ppo['value_norm']['var']."""
    if depth > 20:
        raise ValueError(f"{where} is nested more than 20 levels deep")
    items = obj.items() if isinstance(obj, dict) else enumerate(obj)
    for k, v in items:
        at = f"{where}[{k!r}]" if where else str(k)
        if isinstance(v, torch.Tensor):
            yield at, k, v
        elif isinstance(v, dict | list | tuple):
            yield from _tensors(v, at, depth + 1)


def checkpoint_problem(data) -> str | None:
    """What makes a loaded file not a polymimic checkpoint, in a few words (None: nothing).
    Checks structure, types, JSON, finiteness and the checksum; the humanoid signature and the
    fit of the weights to their config are the loader's checks."""
    if not isinstance(data, dict):
        return f"the top level is a {type(data).__name__}, not a dict"
    if data.get("format") != FORMAT:
        return f"format {_short(data.get('format'))}, expected {FORMAT!r}"
    try:
        if CHECKSUM_KEY in data and data[CHECKSUM_KEY] != content_checksum(data):
            return "checksum mismatch (the file changed after it was written)"
    except RecursionError:
        return "entries nested too deeply"
    for key in _REQUIRED:
        if key not in data:
            return f"no '{key}' entry"
    for key, types in _ENTRY_TYPES.items():
        value = data.get(key)
        if key in data and (not isinstance(value, types) or isinstance(value, bool)):
            allowed = " or ".join(t.__name__ for t in types)
            return f"'{key}' is a {type(value).__name__}, expected {allowed}"
    for key in _JSON_ENTRIES:
        if key in data:
            _, wrong = _json_object(data[key], allow_empty=key == "best")
            if wrong:
                return f"'{key}' is {wrong}"
    if "clips" in data and not all(isinstance(c, str) for c in data["clips"]):
        return "'clips' holds a non-string"
    for name in _STATE_DICTS:
        for k, v in data.get(name, {}).items():
            if not isinstance(k, str) or not isinstance(v, torch.Tensor):
                return f"{name}[{_short(k)}] is a {type(v).__name__}, expected a tensor"
            if not v.is_floating_point():
                return f"{name}[{k!r}] is {v.dtype}, expected floating point"
    try:
        tensors = list(_tensors(data, ""))
    except ValueError as e:
        return str(e)
    for at, key, t in tensors:
        if not finite(t):
            return f"{at} holds NaN or inf"
        stat = isinstance(key, str) and key.rsplit(".", 1)[-1] in _STATISTICS
        if stat and t.is_floating_point() and t.numel() and t.min() < 0:
            return f"{at} (a normaliser statistic) is negative"
    return None


def check_state_dict(what: str, name: str, state: dict, expected: dict) -> None:
    """A one-line UserError unless ``state`` (entry ``name`` of checkpoint ``what``) has
    exactly the keys, shapes and dtypes of ``expected`` (a module's state dict; meta tensors
    will do)."""
    missing = [k for k in expected if k not in state]
    extra = [k for k in state if k not in expected]
    wrong = None
    if missing:
        wrong = f"{name} misses {_short(missing)}"
    elif extra:
        wrong = f"{name} has unexpected {_short(extra)}"
    for k, ref in expected.items():
        if wrong:
            break
        t = state[k]
        if tuple(t.shape) != tuple(ref.shape):
            wrong = f"{name}[{k!r}] has shape {tuple(t.shape)}, its config needs {tuple(ref.shape)}"
        elif t.dtype != ref.dtype:
            wrong = f"{name}[{k!r}] is {t.dtype}, expected {ref.dtype}"
    if wrong:
        raise UserError(f"{what}: not a polymimic checkpoint: {wrong}")


def save_checkpoint(path: str | Path, payload: dict, half: bool = False) -> Path:
    """Write payload (+ format fields and checksum) to path atomically. ``half`` stores float
    weights as fp16. Refuses (FloatingPointError) to write NaN or inf tensors."""
    path = Path(path)
    data = {k: v for k, v in payload.items() if k != CHECKSUM_KEY}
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
    for at, _, t in _tensors(data, ""):  # after the fp16 cast, which can overflow
        if not finite(t):
            raise FloatingPointError(f"{path}: not saved: {at} holds NaN or inf")
    data[CHECKSUM_KEY] = content_checksum(data)
    atomic_write(path, lambda tmp: torch.save(data, tmp))
    return path


def load_checkpoint(path: str | Path) -> dict:
    """Load and validate (:func:`checkpoint_problem`, the humanoid signature); config and
    obs_layout come back decoded, fp16 weights as fp32. Raises a one-line UserError naming the
    file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such checkpoint")
    released = released_digest(path)
    if released is not None and hashlib.sha256(path.read_bytes()).hexdigest() != released:
        raise UserError(f"{path}: a shipped model whose bytes differ from its release (SHA256SUMS)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, corrupt, or not a torch file
        what = (str(e).strip().splitlines() or [""])[0][:200]
        raise UserError(f"{path}: not a readable checkpoint ({type(e).__name__}: {what})") from None
    problem = checkpoint_problem(data)
    if problem:
        raise UserError(f"{path}: not a polymimic checkpoint: {problem}")
    if not signature_matches(data.get("humanoid")):
        raise UserError(f"{path}: checkpoint was trained on a different humanoid model")
    for key in ("actor", "critic"):
        if key in data:
            data[key] = {
                k: v.float() if v.dtype == torch.float16 else v for k, v in data[key].items()
            }
    for key in ("config", "obs_layout"):
        data[key] = _json_object(data[key], allow_empty=False)[0]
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
        "init_checkpoint",
    )
    payload = {k: data[k] for k in keep if k in data}
    payload["actor"] = data["actor"]
    payload["source_checkpoint"] = str(src)
    # fp32: fp16 weights moved the walk expert from 0.054 to 0.089 m gt_err (closed loop)
    return save_checkpoint(dst, payload)
