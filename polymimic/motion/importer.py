"""Import any supported motion file into the one clip format.

Sources: BVH (ACCAD skeleton, retargeted), AMASS-style npz (SMPL-H / SMPL-X), SMPL motion
pickles (PHC / SMPLSim, MoSh++: :mod:`polymimic.motion.smpl_pkl`, loaded without running any
of their code) and polymimic's own clip files (an earlier import, used as it is). Every clip
records where it came from and under which licence: the source's own ``licence`` /
``attribution`` keys, or ``--licence``, else "unknown".
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from tqdm import tqdm

from polymimic.dataset import ClipSpec, clips_dir, load_spec
from polymimic.errors import UserError
from polymimic.motion.amass import clip_from_smpl, read_amass
from polymimic.motion.bvh import import_bvh
from polymimic.motion.clip import Clip, is_clip_file, load_clip, save_clip
from polymimic.motion.smpl_pkl import read_pkl
from polymimic.motion.upaxis import UP_CHOICES
from polymimic.utils import check_output_dir

SUFFIXES = (".bvh", ".npz", ".pkl")
UNKNOWN_LICENCE = "unknown (not stated by the source; give it with --licence)"


def _check_up(path: Path, suffix: str, up: str) -> None:
    if up not in UP_CHOICES:
        raise UserError(f"--up must be one of {', '.join(UP_CHOICES)}, got {up!r}")
    if suffix == ".bvh" and up == "z":
        raise UserError(f"{path}: BVH files are read y-up (the BVH convention); --up z is not "
                        "supported for .bvh")  # fmt: skip


def import_clips(
    path: Path,
    name: str | None = None,
    fps: float = 30.0,
    start_s: float | None = None,
    end_s: float | None = None,
    fps_in: float | None = None,
    up: str = "auto",
) -> list[Clip]:
    """Every clip of one motion file (a pickle may hold several; other files hold one).

    ``fps``: the output rate; ``fps_in``: the source rate of a file that stores none; ``up``:
    the source's up axis ("auto": the file's statement, else detected).
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    suffix = path.suffix.lower()
    _check_up(path, suffix, up)
    if suffix == ".bvh":
        if fps_in is not None:
            raise UserError(f"{path}: a BVH file states its frame time; --fps-in is for "
                            "sources without a rate")  # fmt: skip
        clips = [import_bvh(path, name=name or path.stem, fps=fps, start_s=start_s, end_s=end_s)]
    elif suffix == ".npz" and is_clip_file(path):
        clips = [_clip_as_it_is(path, name, fps, start_s, end_s, fps_in)]
    elif suffix in (".npz", ".pkl"):
        motions = [(path.stem, read_amass(path, fps_in))] if suffix == ".npz" else None
        motions = motions or read_pkl(path, fps_in)
        if name is not None and len(motions) > 1:
            raise UserError(f"{path}: holds {len(motions)} motions; a single name cannot be given")
        clips = [
            clip_from_smpl(m, name or key, fps, start_s, end_s, up) for key, m in motions
        ]  # fmt: skip
    else:
        raise UserError(
            f"{path}: unsupported motion file type '{suffix}' (expected {', '.join(SUFFIXES)})"
        )
    return clips


def _clip_as_it_is(path: Path, name, fps, start_s, end_s, fps_in) -> Clip:
    """A polymimic clip file (``motions import`` wrote it): loaded, renamed if ``name`` is
    given; resampling or cropping it is refused, as its source is where that belongs."""
    clip = load_clip(path)
    if fps_in is not None or start_s is not None or end_s is not None:
        raise UserError(f"{path}: a polymimic clip file is used as it is; crop or give rates "
                        "when importing its source")  # fmt: skip
    if abs(clip.fps - fps) > 1e-6:
        raise UserError(f"{path}: a polymimic clip file at {clip.fps:g} fps, asked for {fps:g} "
                        "fps; re-import its source at that rate")  # fmt: skip
    if name:
        clip.name = name
    return clip


def set_licence(clip: Clip, licence: str | None) -> Clip:
    """Record ``licence`` (given by the user) in the clip's meta; without one, keep what the
    source carried, else mark it unknown."""
    if licence:
        clip.meta["licence"] = licence
    elif not (clip.meta.get("licence") or clip.meta.get("attribution")):
        clip.meta["licence"] = UNKNOWN_LICENCE
    return clip


def import_file(path: Path, name: str | None = None, **options) -> Clip:
    """The one clip of a motion file (see :func:`import_clips` for the options)."""
    clips = import_clips(path, name, **options)
    if len(clips) != 1:
        raise UserError(f"{path}: holds {len(clips)} motions; import it with `motions import`")
    return clips[0]


def expand_sources(sources: list[Path], suffixes=SUFFIXES) -> list[Path]:
    """Files and folders (searched recursively for the suffixes) -> files, in order."""
    files: list[Path] = []
    for src in map(Path, sources):
        if src.is_dir():
            found = sorted(p for p in src.rglob("*") if p.suffix.lower() in suffixes)
            if not found:
                raise UserError(f"{src}: folder holds no {', '.join(suffixes)} files")
            files.extend(found)
        elif src.is_file():
            files.append(src)
        else:
            raise UserError(f"{src}: no such file or folder")
    return files


@dataclass
class ImportResult:
    """What an import wrote, and (with ``keep_going``) the sources it could not import."""

    written: list[Path]
    failed: list[tuple[Path, str]]  # (source, one-line reason naming it)


def _read_each(
    jobs: list[tuple[Path, Callable[[], list[Clip]]]], keep_going: bool, progress: bool
) -> tuple[list[Clip], list[tuple[Path, str]]]:
    """Run each source's reader in order (with ``progress``, under a bar over the files on a
    terminal: the file being read, the frames per second so far); refuse two sources that give
    the same clip name. Without ``keep_going`` the first failure raises; with it each failure
    is recorded and the next source is read."""
    by_name: dict[str, Path] = {}
    clips: list[Clip] = []
    failed: list[tuple[Path, str]] = []
    frames, seconds = 0, 0.0
    disable = None if progress else True  # None: tqdm's own rule, a bar on terminals only
    with tqdm(jobs, desc="import", unit="file", disable=disable, dynamic_ncols=True) as bar:
        for source, read in bar:
            rate = f", {frames / seconds:.0f} frames/s" if seconds else ""
            bar.set_postfix_str(f"{source.name}{rate}")
            t0 = time.perf_counter()
            try:
                read_clips = read()
                for clip in read_clips:
                    if clip.name in by_name:
                        raise UserError(
                            f"name clash: {by_name[clip.name]} and {source} both give the clip "
                            f"'{clip.name}'; import them separately or rename one"
                        )
            except Exception as e:
                if not keep_going:
                    raise
                reason = (
                    str(e)
                    if isinstance(e, UserError)
                    else f"internal error: {type(e).__name__}: {e}"
                )
                failed.append((source, " ".join(reason.split())))
                continue
            seconds += time.perf_counter() - t0
            frames += sum(c.num_frames for c in read_clips)
            by_name.update((c.name, source) for c in read_clips)
            clips.extend(read_clips)
    return clips, failed


def _read_licensed(path: Path, licence: str | None, **options) -> list[Clip]:
    return [set_licence(c, licence) for c in import_clips(path, **options)]


def _write_all(clips: list[Clip], out_dir: Path) -> list[Path]:
    return [save_clip(c, out_dir / f"{c.name}.npz") for c in clips]


def import_paths(
    sources: list[Path],
    out_dir: Path,
    fps: float = 30.0,
    fps_in: float | None = None,
    up: str = "auto",
    licence: str | None = None,
    keep_going: bool = False,
    progress: bool = False,
) -> ImportResult:
    """Import files or folders into out_dir/<name>.npz, each clip with its licence (see
    :func:`set_licence`). The output folder is checked first, all inputs are read before any
    write, and two sources that would write the same clip are refused. Without ``keep_going``
    one bad source writes nothing; with it the others are written and the bad ones listed."""
    out_dir = check_output_dir(out_dir)
    files = expand_sources(sources)
    jobs = [(f, partial(_read_licensed, f, licence, fps=fps, fps_in=fps_in, up=up)) for f in files]
    clips, failed = _read_each(jobs, keep_going, progress)
    return ImportResult(_write_all(clips, out_dir), failed)


def import_spec(spec: ClipSpec, fps: float = 30.0) -> Clip:
    clip = import_file(spec.source, name=spec.name, fps=fps, start_s=spec.start_s, end_s=spec.end_s)
    clip.meta["dataset_source"] = spec.source.name
    return clip


def _read_attributed(spec: ClipSpec) -> list[Clip]:
    clip = import_spec(spec)
    clip.meta["attribution"] = spec.attribution
    return [clip]


def import_shipped(
    out_dir: Path | None = None, keep_going: bool = False, progress: bool = False
) -> ImportResult:
    """Import every clip named in the dataset spec into the data folder's clips/ (or out_dir);
    ``keep_going`` and ``progress`` as for :func:`import_paths`. The clips of an included spec
    are its folder's, not imported again here (so that the same name means the same file)."""
    specs = load_spec()[0]
    out_dir = check_output_dir(Path(out_dir) if out_dir else clips_dir())
    jobs = [(s.source, partial(_read_attributed, s)) for s in specs if not s.included]
    clips, failed = _read_each(jobs, keep_going, progress)
    return ImportResult(_write_all(clips, out_dir), failed)
