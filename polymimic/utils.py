"""Small file-system utilities shared by every module that writes files."""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

from polymimic.errors import UserError

# atomic_write's temporary files: ".<target name>.<mkstemp's 8 random characters>.tmp"
_TMP_PREFIX, _TMP_SUFFIX = ".", ".tmp"
_TMP_NAME = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")

# pseudo file systems: nothing a user means to keep is written there
_SYSTEM_FOLDERS = (Path("/proc"), Path("/sys"), Path("/dev"))


def atomic_write(path: Path, write) -> None:
    """Call write(tmp_path) and move the result onto path; no partial file is ever left
    at path (a kill during write leaves the tmp file, which :func:`remove_stale_tmp` removes)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        dir=path.parent, prefix=f"{_TMP_PREFIX}{path.name}.", suffix=_TMP_SUFFIX
    )
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def remove_stale_tmp(folder: str | Path) -> list[Path]:
    """Delete the temporary files that interrupted atomic writes left in ``folder`` (call it
    when a writer that owns the folder starts, e.g. a run in its run folder); returns them."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for p in folder.iterdir():
        if _TMP_NAME.match(p.name) and p.is_file():
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _output_problem(path: Path) -> str | None:
    """Why a folder could not be made at (or exist as) ``path`` for writing (None: it can)."""
    absolute = Path(os.path.abspath(path))
    resolved = absolute.resolve()
    for system in _SYSTEM_FOLDERS:
        if resolved == system or system in resolved.parents:
            return f"is inside {system}, not a place for output"
    existing = _nearest_existing(absolute)
    if not existing.is_dir():
        return f"is under {existing}, which is a file, not a folder"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"cannot be written ({existing} is not writable)"
    return None


def check_output_dir(path: str | Path, option: str = "--out") -> Path:
    """The one check of an output folder before any work: ``path`` is a folder or can be made
    one, writable, outside /proc, /sys and /dev. A one-line UserError naming ``option``
    otherwise. Creates nothing."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{option} {path}: is an existing file, expected a folder")
    problem = _output_problem(path)
    if problem:
        raise UserError(f"{option} {path}: {problem}")
    return path


def check_output_file(path: str | Path, option: str = "--out") -> Path:
    """The same for an output file: not an existing folder, and its folder as above (an
    existing file is overwritten)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{option} {path}: is an existing folder, expected a file")
    problem = _output_problem(path.parent)
    if problem:
        raise UserError(f"{option} {path}: {problem}")
    return path
