"""The shipped dataset: the spec file naming every clip, and where clip files live."""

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


def data_dir() -> Path:
    """The data folder: $POLYMIMIC_DATA, else the repository's data/ beside the package."""
    env = os.environ.get("POLYMIMIC_DATA")
    return Path(env) if env else Path(__file__).resolve().parent.parent / "data"


def spec_path() -> Path:
    return data_dir() / "dataset.toml"


def clips_dir() -> Path:
    return data_dir() / "clips"


@dataclass(frozen=True)
class ClipSpec:
    name: str
    source: Path  # absolute path of the raw file
    start_s: float | None = None
    end_s: float | None = None


def load_spec(path: Path | None = None) -> tuple[list[ClipSpec], str]:
    """The clip list and the attribution text of a dataset spec file."""
    path = Path(path) if path else spec_path()
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: dataset spec not found") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{path}: not valid TOML ({e})") from None
    specs = []
    for i, entry in enumerate(raw.get("clip", [])):
        if "name" not in entry or "source" not in entry:
            raise UserError(f"{path}: clip entry {i} needs 'name' and 'source'")
        specs.append(
            ClipSpec(
                name=entry["name"],
                source=(path.parent / entry["source"]).resolve(),
                start_s=entry.get("start_s"),
                end_s=entry.get("end_s"),
            )
        )
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise UserError(f"{path}: clip names are not unique")
    return specs, raw.get("attribution", "")


def clip_names() -> list[str]:
    return [s.name for s in load_spec()[0]]


def resolve_clip(name_or_path: str) -> Path:
    """A clip name from the spec, or a path to a clip file, -> the clip file's path."""
    p = Path(name_or_path)
    if p.suffix == ".npz" or p.exists():
        if not p.exists():
            raise UserError(f"{p}: no such clip file")
        return p
    names = clip_names()
    if name_or_path not in names:
        raise UserError(
            f"clip '{name_or_path}' is not in the dataset spec {spec_path()} "
            f"(known: {', '.join(names)})"
        )
    path = clips_dir() / f"{name_or_path}.npz"
    if not path.exists():
        raise UserError(
            f"{path}: clip '{name_or_path}' is not imported yet; run `polymimic motions import`"
        )
    return path
