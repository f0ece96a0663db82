"""What ships inside the package, and where commands find it: the dataset (the spec file naming
every clip, the clip files, the raw sources) and the released models.

Everything lives under the installed package (``polymimic/data/``, ``polymimic/models/``), so a
non-editable install finds it from any working directory. ``$POLYMIMIC_DATA`` names a data folder
of your own (a ``dataset.toml`` and its ``clips/``) that replaces the shipped one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from polymimic.errors import UserError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

PAPER_CLIPS = ("walk", "skip_to_stand", "crouch", "crouch_to_lie", "swing", "crawl")

_PACKAGE = Path(__file__).resolve().parent
SHIPPED_DATA = _PACKAGE / "data"
_MODELS = _PACKAGE / "models"
SHIPPED_EXPERTS = _MODELS / "experts"  # experts/<clip>.pt: the stage-1 expert of <clip>
_UNIFIED = _MODELS / "unified"  # unified/<name>.pt: Table 1's unified policies
_RELEASED_INDEX = _MODELS / "released.toml"
_RELEASED_DIGESTS = _MODELS / "SHA256SUMS"  # `sha256sum` of every shipped .pt, as released


def data_dir() -> Path:
    """The data folder: $POLYMIMIC_DATA, else the one shipped in the package."""
    env = os.environ.get("POLYMIMIC_DATA")
    return Path(env) if env else SHIPPED_DATA


def spec_path() -> Path:
    return data_dir() / "dataset.toml"


def clips_dir() -> Path:
    return data_dir() / "clips"


def import_dir() -> Path:
    """Where `motions import` writes the spec's clips unless told: $POLYMIMIC_DATA/clips (your
    data folder), else ./clips; never into the installed package, which need not be writable."""
    return clips_dir() if os.environ.get("POLYMIMIC_DATA") else Path("clips")


@dataclass(frozen=True)
class ClipSpec:
    name: str
    source: Path  # absolute path of the raw file
    start_s: float | None = None
    end_s: float | None = None
    family: str = ""  # the kind of motion (walk, turn, run, ...), for splits and tables
    retarget_note: str = ""  # why the clip misses a retarget goal (it is still usable)
    # the clips/ folder of the spec that names it: an included spec's clips stay in its folder
    home: Path | None = None
    included: bool = False  # named by an included spec, not by the data folder's own
    attribution: str = ""  # its own spec's (an including spec may credit other data)


def clip_file(spec: ClipSpec) -> Path:
    """Where a spec clip's file is: its own spec's clips/ folder (the data folder's, unless an
    included spec names it)."""
    return (spec.home or clips_dir()) / f"{spec.name}.npz"


def _read_spec(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: dataset spec not found") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{path}: not valid TOML ({e})") from None


SHIPPED_SPEC_NAME = "polymimic"  # what `include` names the shipped spec by, wherever installed


def _included_path(entry, path: Path) -> Path:
    if not isinstance(entry, str):
        raise UserError(f"{path}: 'include' must be a list of spec paths, got {entry!r}")
    if entry == SHIPPED_SPEC_NAME:
        return SHIPPED_DATA / "dataset.toml"
    return (path.parent / entry).resolve()


def _spec_tables(
    path: Path, seen: tuple[Path, ...] = (), done: set | None = None
) -> tuple[list[dict], dict, list[str]]:
    """A spec's clip entries (``source`` made absolute), groups and attributions, those of the
    specs it ``include``s first (``"polymimic"``: the shipped one; else a path relative to it),
    so a data folder of your own can extend the shipped dataset without copying it. A spec
    included twice (two includes that both include the shipped one) counts once."""
    home = path.parent / "clips"  # as given: messages name the folder the way the user did
    path = path.resolve()
    if path in seen:
        raise UserError(f"{path}: the spec includes itself (through {seen[-1]})")
    done = set() if done is None else done
    if path in done:
        return [], {}, []
    done.add(path)
    raw = _read_spec(path)
    includes = raw.get("include", [])
    if not isinstance(includes, list):
        raise UserError(f"{path}: 'include' must be a list of spec paths, got {includes!r}")
    entries: list[dict] = []
    groups: dict = {}
    attributions: list[str] = []
    for inc in includes:
        e, g, a = _spec_tables(_included_path(inc, path), (*seen, path), done)
        entries += e
        groups |= g
        attributions += [t for t in a if t not in attributions]
    entries = [{**e, "included": True} for e in entries]
    for i, entry in enumerate(raw.get("clip", [])):
        if "name" not in entry or "source" not in entry:
            raise UserError(f"{path}: clip entry {i} needs 'name' and 'source'")
        source = (path.parent / entry["source"]).resolve()
        attribution = raw.get("attribution", "")
        entries.append({**entry, "source": source, "home": home, "attribution": attribution})
    own_groups = raw.get("groups", {})
    clash = sorted(set(own_groups) & set(groups))
    if clash:
        raise UserError(f"{path}: group(s) {clash} are already defined by an included spec")
    groups |= own_groups
    if raw.get("attribution") and raw["attribution"] not in attributions:
        attributions.append(raw["attribution"])
    return entries, groups, attributions


def load_spec(path: Path | None = None) -> tuple[list[ClipSpec], str]:
    """The clip list and the attribution text of a dataset spec file (with its includes)."""
    path = Path(path) if path else spec_path()
    entries, _, attributions = _spec_tables(path)
    specs = [
        ClipSpec(
            name=entry["name"],
            source=entry["source"],
            start_s=entry.get("start_s"),
            end_s=entry.get("end_s"),
            family=str(entry.get("family", "")),
            retarget_note=str(entry.get("retarget_note", "")),
            home=entry["home"],
            included=entry.get("included", False),
            attribution=entry["attribution"],
        )
        for entry in entries
    ]
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise UserError(f"{path}: clip names are not unique (with its includes): {twice}")
    return specs, "\n".join(attributions)


def clip_names() -> list[str]:
    return [s.name for s in load_spec()[0]]


def clip_groups(path: Path | None = None) -> dict[str, tuple[str, ...]]:
    """The spec's ``[groups]`` (with its includes'), each resolved to its clip names: a group
    is a list of clip and group names (a group stands for its clips), or ``{of = "GROUP",
    without = "GROUP"}`` (the first group's clips less the second's, in order)."""
    path = Path(path) if path else spec_path()
    entries, table, _ = _spec_tables(path)
    clips = {entry.get("name") for entry in entries}
    resolved: dict[str, tuple[str, ...]] = {}

    def resolve(name: str, seen: tuple[str, ...]) -> tuple[str, ...]:
        if name in resolved:
            return resolved[name]
        if name not in table:
            raise UserError(f"{path}: group '{seen[-1]}' names '{name}', which is no group")
        if name in seen:
            raise UserError(f"{path}: group '{name}' is defined through itself")
        group = table[name]
        if isinstance(group, dict):
            if set(group) != {"of", "without"}:
                raise UserError(f"{path}: group '{name}' needs exactly 'of' and 'without'")
            left = set(resolve(group["without"], (*seen, name)))
            members = tuple(c for c in resolve(group["of"], (*seen, name)) if c not in left)
        else:
            if not isinstance(group, list) or not all(isinstance(c, str) for c in group):
                raise UserError(f"{path}: group '{name}' must be a list of clip or group names")
            unknown = [c for c in group if c not in clips and c not in table]
            if unknown:
                raise UserError(f"{path}: group '{name}' names unknown clip(s) {unknown}")
            inner = (*seen, name)
            expanded = (m for c in group for m in (resolve(c, inner) if c in table else (c,)))
            members = tuple(dict.fromkeys(expanded))
        resolved[name] = members
        return members

    for name in table:
        if name in clips:
            raise UserError(f"{path}: '{name}' is both a clip and a group")
        resolve(name, ())
    return resolved


def expand_clips(names) -> tuple[str, ...]:
    """Clip names with each group name (see :func:`clip_groups`) replaced by its clips, each
    clip once, in order. Without a dataset spec there are no groups."""
    groups = clip_groups() if spec_path().is_file() else {}
    expanded = (c for name in names for c in groups.get(name, (name,)))
    return tuple(dict.fromkeys(expanded))


def resolve_clip(name_or_path: str) -> Path:
    """A clip name from the spec, or a path to a clip file, -> the clip file's path."""
    p = Path(name_or_path)
    if p.suffix == ".npz" or p.exists():
        if not p.exists():
            raise UserError(f"{p}: no such clip file")
        return p
    specs = {s.name: s for s in load_spec()[0]}
    names = list(specs)
    if name_or_path not in specs:
        if name_or_path in clip_groups():
            raise UserError(f"'{name_or_path}' is a group of clips; name one clip here")
        raise UserError(
            f"clip '{name_or_path}' is not in the dataset spec {spec_path()} "
            f"(known: {', '.join(names)})"
        )
    spec = specs[name_or_path]
    path = clip_file(spec)
    if not path.exists():
        folder = spec.home.parent if spec.home else data_dir()
        how = (
            f"POLYMIMIC_DATA={folder} polymimic motions import"
            if spec.included
            else f"polymimic motions import --out {path.parent}"
        )
        raise UserError(f"{path}: clip '{name_or_path}' is not imported yet; run `{how}`")
    return path


@dataclass(frozen=True)
class ReleasedModel:
    name: str  # what `--checkpoint NAME` takes
    kind: str  # "expert" or "unified"
    path: Path


def released_models() -> dict[str, ReleasedModel]:
    """The checkpoints shipped in the package by name: each expert by its clip, then each
    unified policy by its file's stem."""
    models = {}
    for kind, folder in (("expert", SHIPPED_EXPERTS), ("unified", _UNIFIED)):
        for path in sorted(folder.glob("*.pt")):
            models[path.stem] = ReleasedModel(path.stem, kind, path)
    return models


def resolve_checkpoint(name_or_path: str | Path) -> Path:
    """A checkpoint path, or the name of a released model, -> the checkpoint's path. A path
    (an existing file, or a name ending in .pt) wins over a model of the same name."""
    p = Path(name_or_path)
    if p.suffix == ".pt" or p.exists():
        return p  # the checkpoint loader reports a missing or unreadable file
    models = released_models()
    if str(name_or_path) not in models:
        raise UserError(
            f"'{name_or_path}' is neither a checkpoint file nor a released model "
            f"(released: {', '.join(models)}; `polymimic models` lists them with their paths)"
        )
    return models[str(name_or_path)].path


def released_digest(path: str | Path) -> str | None:
    """The sha256 a shipped model file was released with (None for any other file): the
    models written before checkpoints carried their own checksum are verified by this."""
    path = Path(path).resolve()
    if _MODELS not in path.parents or not _RELEASED_DIGESTS.is_file():
        return None
    for line in _RELEASED_DIGESTS.read_text().splitlines():
        digest, _, name = line.partition("  ")
        if (_MODELS / name).resolve() == path:
            return digest
    return None


def demo_policy() -> tuple[str, Path]:
    """The unified policy `polymimic demo` runs, as named by the released-models index:
    (its Table 1 experiment, its checkpoint path)."""
    demo = tomllib.loads(_RELEASED_INDEX.read_text())["demo"]
    return demo["experiment"], released_models()[demo["model"]].path


def track_policy() -> Path:
    """The unified policy `polymimic track` runs by default, as named by the released-models
    index: the one trained on the most motion."""
    track = tomllib.loads(_RELEASED_INDEX.read_text())["track"]
    return released_models()[track["model"]].path
