"""Import any supported motion file (BVH, AMASS npz) into the one clip format."""

from __future__ import annotations

from pathlib import Path

from polymimic.dataset import ClipSpec, clips_dir, load_spec
from polymimic.errors import UserError
from polymimic.motion.amass import import_amass
from polymimic.motion.bvh import import_bvh
from polymimic.motion.clip import Clip, save_clip

SUFFIXES = (".bvh", ".npz")


def import_file(
    path: Path,
    name: str | None = None,
    fps: float = 30.0,
    start_s: float | None = None,
    end_s: float | None = None,
) -> Clip:
    """Read one BVH (ACCAD skeleton) or AMASS npz file and return the retargeted clip."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    name = name or path.stem
    suffix = path.suffix.lower()
    if suffix == ".bvh":
        return import_bvh(path, name=name, fps=fps, start_s=start_s, end_s=end_s)
    if suffix == ".npz":
        return import_amass(path, name=name, fps=fps, start_s=start_s, end_s=end_s)
    raise UserError(f"{path}: unsupported motion file type '{suffix}' (expected .bvh or .npz)")


def _expand(sources: list[Path]) -> list[Path]:
    files: list[Path] = []
    for src in sources:
        if src.is_dir():
            found = sorted(p for p in src.rglob("*") if p.suffix.lower() in SUFFIXES)
            if not found:
                raise UserError(f"{src}: folder holds no .bvh or .npz files")
            files.extend(found)
        elif src.is_file():
            files.append(src)
        else:
            raise UserError(f"{src}: no such file or folder")
    return files


def import_paths(sources: list[Path], out_dir: Path, fps: float = 30.0) -> list[Path]:
    """Import files or folders into out_dir/<stem>.npz. All inputs are read before any write."""
    clips = [import_file(f, fps=fps) for f in _expand(sources)]
    return [save_clip(c, Path(out_dir) / f"{c.name}.npz") for c in clips]


def import_spec(spec: ClipSpec, fps: float = 30.0) -> Clip:
    clip = import_file(spec.source, name=spec.name, fps=fps, start_s=spec.start_s, end_s=spec.end_s)
    clip.meta["dataset_source"] = spec.source.name
    return clip


def import_shipped(out_dir: Path | None = None) -> list[Path]:
    """Import every clip named in the dataset spec into the data folder's clips/ (or out_dir)."""
    specs, attribution = load_spec()
    out_dir = Path(out_dir) if out_dir else clips_dir()
    written = []
    for spec in specs:
        clip = import_spec(spec)
        clip.meta["attribution"] = attribution
        written.append(save_clip(clip, out_dir / f"{spec.name}.npz"))
    return written
