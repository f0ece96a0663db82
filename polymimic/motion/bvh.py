"""BVH files: a small parser of our own, forward kinematics, crop/resample, and the importer.

Conventions of the parsed result (:class:`BvhMotion`):

- the file's frame (for ACCAD and SMPL: x left, y up, z forward) is converted ONCE, on reading,
  to MuJoCo's z-up frame (x forward, y left, z up): ``(x_mj, y_mj, z_mj) = (z, x, y)``. This is
  a pure axis permutation, so it is a rotation and FK commutes with it;
- lengths are converted to metres (``unit_scale``, default 0.01: BVH files here are in cm);
- each joint's local rotation is the product of its rotation channels in the order they are
  listed (intrinsic reading): ``Zrotation Xrotation Yrotation`` gives ``R = Rz Rx Ry``;
- position channels are absolute: the root's OFFSET is ignored and its position comes from the
  channels alone; a non-root joint with position channels takes them in place of its OFFSET;
- End Sites are joints without channels, named ``<parent>_End``.

Every problem with the input raises :class:`polymimic.errors.UserError` whose message starts
with the file path and names the problem.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from polymimic.errors import UserError
from polymimic.motion.clip import MAX_FRAMES, MAX_POSITION_M, check_fps, clip_from_qpos
from polymimic.motion.retarget import retarget
from polymimic.rotations import axis_rotation, matrix_to_quat, quat_slerp, quat_to_matrix

# v_mj = P @ v_file for the (x left, y up, z forward) file frame.
FILE_TO_MJ = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
CM = 0.01
FPS_TOLERANCE = 1e-3  # relative; Frame Time 0.0333333 counts as 30 fps
_ROT_CHANNELS = {"Xrotation": 0, "Yrotation": 1, "Zrotation": 2}
_POS_CHANNELS = {"Xposition": 0, "Yposition": 1, "Zposition": 2}
# ASCII only: Python's float() also reads other scripts' digits ('٣', '５') and underscores
_NUMBER = re.compile(
    r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?|[+-]?(nan|inf|infinity)", re.I
)
_COUNT = re.compile(r"[0-9]{1,18}")  # at most 18 digits: int() stays cheap
# Limits on what a file may declare (ACCAD files: 27 joints, 6 deep, a few thousand frames)
MAX_FILE_BYTES = 256 * 2**20
MAX_JOINTS = 1000
MAX_DEPTH = 200
MAX_FRAME_JOINTS = 5_000_000  # frames x joints: the (F, J, 3, 3) rotations take 360 MB
FRAME_TIME_S = (1e-4, 1.0)  # 10 kHz to 1 Hz
MAX_ANGLE_DEG = 1e5  # a rotation channel beyond 100,000 degrees is damage, not a recording


@dataclass
class BvhSkeleton:
    names: list[str]  # joints in file order (parents first); End Sites are "<parent>_End"
    parents: np.ndarray  # (J,) int, -1 for the root
    offsets: np.ndarray  # (J, 3) in the file's frame and units
    channels: list[list[str]]  # per joint, in file order; End Sites have none

    @property
    def num_channels(self) -> int:
        return sum(len(c) for c in self.channels)

    def index(self, name: str) -> int:
        return self.names.index(name)


@dataclass
class BvhFile:
    path: Path
    skeleton: BvhSkeleton
    frame_time: float  # s
    values: np.ndarray  # (F, C) raw channel values, file units and degrees


@dataclass
class BvhMotion:
    """A BVH motion in MuJoCo z-up metres: local joint rotations and joint translations."""

    path: Path
    names: list[str]
    parents: np.ndarray  # (J,)
    offsets: np.ndarray  # (J, 3) rest offsets, MuJoCo frame, metres (root entry unused)
    local_rot: np.ndarray  # (F, J, 3, 3) local rotation matrices, MuJoCo frame
    local_pos: np.ndarray  # (F, J, 3) joint position in its parent frame (root: world), m
    fps: float
    source_fps: float
    start_s: float = 0.0  # time of frame 0 in the source file

    @property
    def num_frames(self) -> int:
        return int(self.local_rot.shape[0])

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise UserError(f"{self.path}: the BVH skeleton has no joint '{name}'") from None

    def fk(self) -> tuple[np.ndarray, np.ndarray]:
        """World joint positions (F, J, 3) [m] and rotations (F, J, 3, 3), MuJoCo z-up."""
        F, J = self.local_rot.shape[:2]
        pos = np.zeros((F, J, 3))
        rot = np.zeros((F, J, 3, 3))
        for j in range(J):
            p = self.parents[j]
            if p < 0:
                rot[:, j] = self.local_rot[:, j]
                pos[:, j] = self.local_pos[:, j]
            else:
                rot[:, j] = rot[:, p] @ self.local_rot[:, j]
                pos[:, j] = pos[:, p] + np.einsum("fab,fb->fa", rot[:, p], self.local_pos[:, j])
        return pos, rot


# --------------------------------------------------------------------------------------------
# Parsing
#
# Every count the file declares is checked against what the file holds, and against the limits
# below, before anything is allocated from it; the hierarchy is read without recursion.


def _show(tok: str, limit: int = 40) -> str:
    """A token as quoted in an error message: at most ``limit`` characters."""
    return tok if len(tok) <= limit else tok[: limit - 3] + "..."


class _Tokens:
    """The hierarchy's whitespace-separated tokens, split off line by line as the parser asks
    for them: a file that breaks a limit (e.g. 100,000 joints) is refused at the line that
    breaks it, without tokenising the rest."""

    def __init__(self, path: Path, lines: Iterable[str]):
        self.path = path
        self._lines = enumerate(lines, start=1)
        self._pending: list[str] = []  # the current line's tokens still to read, reversed
        self._lineno: int | None = None  # the line of the next token (at the end: the last)
        self._fill()

    def _fill(self) -> None:
        while not self._pending:
            numbered = next(self._lines, None)
            if numbered is None:
                return
            lineno, line = numbered
            self._pending = line.split()[::-1]
            if self._pending:
                self._lineno = lineno

    def fail(self, msg: str, lineno: int | None = None):
        where = f" (line {lineno})" if lineno else ""
        raise UserError(f"{self.path}: {msg}{where}")

    def peek(self) -> str | None:
        return self._pending[-1] if self._pending else None

    def line(self) -> int | None:
        return self._lineno

    def next(self, what: str) -> str:
        if not self._pending:
            self.fail(f"truncated file: expected {what}, found end of file")
        tok = self._pending.pop()
        if not self._pending:
            self._fill()
        return tok

    def expect(self, word: str, context: str = "") -> None:
        lineno = self.line()
        tok = self.next(f"'{word}'")
        if tok != word:
            self.fail(f"expected '{word}'{context}, found '{_show(tok)}'", lineno)

    def number(self, what: str) -> float:
        lineno = self.line()
        tok = self.next(what)
        if not _NUMBER.fullmatch(tok):
            self.fail(f"malformed number '{_show(tok)}' for {what}", lineno)
        value = float(tok)
        if not math.isfinite(value):
            self.fail(f"NaN or infinite value '{_show(tok)}' for {what}", lineno)
        return value


@dataclass
class _Joints:
    names: list[str]
    parents: list[int]
    offsets: list[list[float]]
    channels: list[list[str]]

    def add(self, tk: _Tokens, name: str, parent: int) -> int:
        """Read a joint's '{ OFFSET x y z' and append it; -> its index."""
        lineno = tk.line()
        if len(self.names) >= MAX_JOINTS:
            tk.fail(f"more than {MAX_JOINTS} joints", lineno)
        if name in self.names:
            tk.fail(f"joint name '{_show(name)}' appears twice", lineno)
        self.names.append(name)
        self.parents.append(parent)
        self.channels.append([])
        tk.expect("{", f" after joint '{_show(name)}'")
        tk.expect("OFFSET", f" in joint '{_show(name)}'")
        self.offsets.append([tk.number(f"OFFSET of '{_show(name)}'") for _ in range(3)])
        return len(self.names) - 1


def _read_channels(tk: _Tokens, name: str, lineno: int | None) -> list[str]:
    count_tok = tk.next("channel count")
    if not _COUNT.fullmatch(count_tok) or int(count_tok) > 6:
        tk.fail(f"channel count '{_show(count_tok)}' of joint '{name}' is not 0 to 6", lineno)
    channels: list[str] = []
    for _ in range(int(count_tok)):
        ch = tk.next(f"a channel name of joint '{name}'")
        if ch not in _ROT_CHANNELS and ch not in _POS_CHANNELS:
            tk.fail(f"unknown channel '{_show(ch)}' in joint '{name}'", lineno)
        if ch in channels:
            tk.fail(f"channel '{ch}' appears twice in joint '{name}'", lineno)
        channels.append(ch)
    return channels


def _parse_hierarchy(tk: _Tokens) -> _Joints:
    """ROOT and its joints, read with an explicit stack of the joints still open."""
    joints = _Joints(names=[], parents=[], offsets=[], channels=[])
    tk.expect("ROOT")
    open_joints = [joints.add(tk, tk.next("root joint name"), -1)]
    while open_joints:
        idx = open_joints[-1]
        name = _show(joints.names[idx])
        lineno = tk.line()
        tok = tk.next(f"'}}' closing joint '{name}'")
        if tok == "}":
            open_joints.pop()
        elif tok == "CHANNELS":
            if joints.channels[idx]:
                tk.fail(f"joint '{name}' has two CHANNELS lines", lineno)
            joints.channels[idx] = _read_channels(tk, name, lineno)
        elif tok == "JOINT":
            if len(open_joints) >= MAX_DEPTH:
                tk.fail(f"joints nested more than {MAX_DEPTH} deep", lineno)
            open_joints.append(joints.add(tk, tk.next("joint name"), idx))
        elif tok == "End":
            tk.expect("Site")
            joints.add(tk, f"{joints.names[idx]}_End", idx)
            lineno = tk.line()
            if tk.next(f"'}}' closing the End Site of '{name}'") != "}":
                tk.fail(f"End Site of '{name}' must hold only an OFFSET (no channels)", lineno)
        else:
            tk.fail(f"unexpected '{_show(tok)}' in joint '{name}'", lineno)
    return joints


def parse_bvh_text(text: str, path: str | Path = "<string>") -> BvhFile:
    """Parse BVH text; ``path`` is only used to name the file in error messages."""
    path = Path(path)
    lines = text.splitlines()
    try:
        m_line = next(i for i, ln in enumerate(lines) if ln.strip() == "MOTION")
    except StopIteration:
        raise UserError(f"{path}: missing MOTION section (is the file truncated?)") from None
    tk = _Tokens(path, lines[:m_line])
    if tk.peek() != "HIERARCHY":
        tk.fail("missing HIERARCHY section at the start of the file")
    tk.next("HIERARCHY")
    joints = _parse_hierarchy(tk)
    if tk.peek() is not None:
        tk.fail(
            f"unexpected '{_show(tk.peek())}' after the hierarchy (only one ROOT is supported)",
            tk.line(),
        )
    skel = BvhSkeleton(
        names=joints.names,
        parents=np.asarray(joints.parents, dtype=np.int64),
        offsets=np.asarray(joints.offsets, dtype=np.float64),
        channels=joints.channels,
    )
    rest = [(i + 1, ln.strip()) for i, ln in enumerate(lines) if i > m_line and ln.strip()]
    dt = _frame_time(path, rest)
    n_frames = _frame_count(path, rest, len(skel.names))
    values = _frame_values(path, rest[2:], n_frames, skel.num_channels)
    return BvhFile(path=path, skeleton=skel, frame_time=dt, values=values)


def _frame_count(path: Path, rest: list[tuple[int, str]], num_joints: int) -> int:
    """The 'Frames:' count, checked against the frame lines that follow and MAX_FRAME_JOINTS."""
    frames = _header_value(path, rest, 0, "Frames:")
    if not _COUNT.fullmatch(frames):
        raise UserError(f"{path}: malformed frame count '{_show(frames)}' (line {rest[0][0]})")
    n_frames = int(frames)
    if n_frames == 0:
        raise UserError(f"{path}: the file has zero frames")
    n_lines = len(rest) - 2
    if n_lines < n_frames:
        raise UserError(
            f"{path}: truncated file: Frames says {n_frames} but only {n_lines} frame lines follow"
        )
    if n_lines > n_frames:
        raise UserError(
            f"{path}: Frames says {n_frames} but {n_lines} frame lines follow "
            f"(line {rest[2 + n_frames][0]} is extra)"
        )
    if n_frames * num_joints > MAX_FRAME_JOINTS:
        raise UserError(
            f"{path}: {n_frames} frames of {num_joints} joints is more than this reader takes "
            f"({MAX_FRAME_JOINTS} joint poses); crop the file first"
        )
    return n_frames


def _frame_time(path: Path, rest: list[tuple[int, str]]) -> float:
    frame_time = _header_value(path, rest, 1, "Frame Time:")
    if not _NUMBER.fullmatch(frame_time):
        raise UserError(f"{path}: malformed Frame Time '{_show(frame_time)}' (line {rest[1][0]})")
    dt = float(frame_time)
    low, high = FRAME_TIME_S
    if not (math.isfinite(dt) and dt > 0):
        raise UserError(f"{path}: Frame Time must be > 0, got {_show(frame_time)}")
    if not low <= dt <= high:
        raise UserError(
            f"{path}: Frame Time {dt:g} s is outside [{low:g}, {high:g}] s (line {rest[1][0]})"
        )
    return dt


def _frame_values(path: Path, data: list[tuple[int, str]], n_frames: int, n_ch: int) -> np.ndarray:
    """(F, C) channel values of the frame lines, allocated only once the lines can hold them."""
    # F lines of C values need F * (2C - 1) characters: with fewer, some line is short
    if sum(len(line) for _, line in data) < n_frames * (2 * n_ch - 1):
        for f, (lineno, line) in enumerate(data):
            _frame_tokens(path, f, lineno, line, n_ch)
    values = np.zeros((n_frames, n_ch))
    for f, (lineno, line) in enumerate(data):
        toks = _frame_tokens(path, f, lineno, line, n_ch)
        for tok in toks:
            if not _NUMBER.fullmatch(tok):
                raise UserError(
                    f"{path}: malformed number '{_show(tok)}' in frame {f} (line {lineno})"
                )
        values[f] = np.array(toks, dtype=np.float64)
        if not np.all(np.isfinite(values[f])):
            raise UserError(f"{path}: NaN or infinite value in frame {f} (line {lineno})")
    return values


def _frame_tokens(path: Path, f: int, lineno: int, line: str, n_ch: int) -> list[str]:
    toks = line.split()
    if len(toks) != n_ch:
        hint = "fewer" if len(toks) < n_ch else "more"
        hint += " values" + ("; the file may be truncated" if len(toks) < n_ch else "")
        raise UserError(
            f"{path}: frame {f} has {len(toks)} values for {n_ch} channels (line {lineno}): {hint}"
        )
    return toks


def _header_value(path: Path, rest: list[tuple[int, str]], i: int, key: str) -> str:
    if len(rest) <= i:
        raise UserError(f"{path}: truncated file: '{key}' missing after MOTION")
    lineno, line = rest[i]
    if not line.startswith(key):
        raise UserError(
            f"{path}: expected '{key}' after MOTION, found '{_show(line)}' (line {lineno})"
        )
    return line[len(key) :].strip()


def read_bvh(path: str | Path) -> BvhFile:
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise UserError(f"{path}: {size} bytes is more than a BVH file this reader takes")
        text = path.read_text(encoding="utf-8-sig", errors="strict")  # -sig: a BOM is skipped
    except FileNotFoundError:
        raise UserError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text BVH file (not valid UTF-8/ASCII)") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None
    return parse_bvh_text(text, path)


# --------------------------------------------------------------------------------------------
# Channels -> local transforms in MuJoCo frame


def _check_ranges(bvh: BvhFile, unit_scale: float) -> None:
    """Refuse offsets and translations beyond 1 km and rotations beyond MAX_ANGLE_DEG."""
    skel = bvh.skeleton
    damaged = "wrong units or a damaged file"
    far = np.abs(skel.offsets).max(axis=1) * unit_scale
    if (far > MAX_POSITION_M).any():
        j = int(np.argmax(far))
        raise UserError(
            f"{bvh.path}: the OFFSET of '{_show(skel.names[j])}' is {far[j]:.4g} m (more than "
            f"1 km): {damaged}"
        )
    is_pos = np.array([ch in _POS_CHANNELS for chans in skel.channels for ch in chans], bool)
    pos = np.abs(bvh.values[:, is_pos]).max(axis=1, initial=0.0) * unit_scale
    if (pos > MAX_POSITION_M).any():
        f = int(np.argmax(pos))
        raise UserError(
            f"{bvh.path}: a translation of frame {f} is {pos[f]:.4g} m (more than 1 km): {damaged}"
        )
    angle = np.abs(bvh.values[:, ~is_pos]).max(axis=1, initial=0.0)
    if (angle > MAX_ANGLE_DEG).any():
        f = int(np.argmax(angle))
        raise UserError(
            f"{bvh.path}: a rotation of frame {f} is {angle[f]:.4g} degrees (more than "
            f"{MAX_ANGLE_DEG:g}): {damaged}"
        )


def to_motion(bvh: BvhFile, unit_scale: float = CM) -> BvhMotion:
    """Local rotations/translations per frame, converted to MuJoCo z-up metres."""
    skel = bvh.skeleton
    _check_ranges(bvh, unit_scale)
    F, J = bvh.values.shape[0], len(skel.names)
    rot_file = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
    pos_file = np.broadcast_to(skel.offsets, (F, J, 3)).copy()
    col = 0
    for j, chans in enumerate(skel.channels):
        if skel.parents[j] < 0 and any(ch in _POS_CHANNELS for ch in chans):
            pos_file[:, j] = 0.0  # the root OFFSET is ignored; its channels are absolute
        for ch in chans:
            v = bvh.values[:, col]
            col += 1
            if ch in _POS_CHANNELS:
                pos_file[:, j, _POS_CHANNELS[ch]] = v
            else:
                rot_file[:, j] = rot_file[:, j] @ axis_rotation(_ROT_CHANNELS[ch], np.radians(v))
    P = FILE_TO_MJ
    local_rot = P @ rot_file @ P.T
    local_pos = pos_file @ P.T * unit_scale
    fps = 1.0 / bvh.frame_time
    if abs(fps - round(fps)) < 1e-4 * fps:
        fps = float(round(fps))  # Frame Time 0.0333333 is 30 fps, rounded in the file
    return BvhMotion(
        path=bvh.path,
        names=list(skel.names),
        parents=skel.parents.copy(),
        offsets=skel.offsets @ P.T * unit_scale,
        local_rot=local_rot,
        local_pos=local_pos,
        fps=fps,
        source_fps=fps,
    )


# --------------------------------------------------------------------------------------------
# Crop and resample


def crop_resample(
    motion: BvhMotion, fps: float, start_s: float | None = None, end_s: float | None = None
) -> BvhMotion:
    """Keep [start_s, end_s] (inclusive, seconds from the file's first frame) at ``fps``.

    If ``fps`` equals the file's rate (within 0.1 %) frames are picked, not interpolated;
    otherwise local rotations are slerped and translations lerped between source frames.
    """
    where = motion.path
    fps = check_fps(fps, str(where), "output frame rate")
    for t in (start_s, end_s):
        if t is not None and not (isinstance(t, int | float) and math.isfinite(t)):
            raise UserError(f"{where}: crop times must be finite numbers, got {t!r}")
    if motion.num_frames < 2:
        raise UserError(f"{where}: the file has {motion.num_frames} frame; a clip needs 2 or more")
    same_rate = abs(fps - motion.fps) <= FPS_TOLERANCE * fps
    # at the same rate frame i is at i / fps (a Frame Time of 0.0333333 means 30 fps exactly)
    src_fps = fps if same_rate else motion.fps
    length_s = (motion.num_frames - 1) / src_fps
    t0 = 0.0 if start_s is None else float(start_s)
    t1 = length_s if end_s is None else min(float(end_s), length_s)
    if t0 < 0 or t0 >= length_s:
        raise UserError(f"{where}: crop start {t0} s is outside the clip (0 to {length_s:.3f} s)")
    if t1 <= t0:
        raise UserError(f"{where}: crop end {end_s} s is not after the start {t0} s")
    if same_rate:
        i0 = math.ceil(t0 * fps - 1e-6)
        i1 = min(math.floor(t1 * fps + 1e-6), motion.num_frames - 1)
        sel = slice(i0, i1 + 1)
        out = replace(
            motion,
            local_rot=motion.local_rot[sel].copy(),
            local_pos=motion.local_pos[sel].copy(),
            fps=float(fps),
            start_s=i0 / fps,
        )
    else:
        n = math.floor((t1 - t0) * fps + 1e-6) + 1
        if n > MAX_FRAMES:
            raise UserError(f"{where}: {n} frames at {fps:g} fps is more than a clip holds")
        times = t0 + np.arange(n) / fps
        x = np.clip(times * src_fps, 0.0, motion.num_frames - 1)
        lo = np.minimum(np.floor(x).astype(np.int64), motion.num_frames - 2)
        w = (x - lo)[:, None, None]
        q = matrix_to_quat(torch.from_numpy(motion.local_rot))
        qi = quat_slerp(q[lo], q[lo + 1], torch.from_numpy(w))
        pos = (1 - w) * motion.local_pos[lo] + w * motion.local_pos[lo + 1]
        local_rot = quat_to_matrix(qi).numpy()
        out = replace(motion, local_rot=local_rot, local_pos=pos, fps=float(fps), start_s=t0)
    if out.num_frames < 2:
        raise UserError(f"{where}: the crop [{t0}, {t1}] s leaves fewer than 2 frames")
    return out


def load_bvh_motion(
    path: str | Path,
    fps: float = 30.0,
    start_s: float | None = None,
    end_s: float | None = None,
) -> BvhMotion:
    """Read, convert to MuJoCo metres, crop and resample a BVH file."""
    return crop_resample(to_motion(read_bvh(path)), fps, start_s, end_s)


# --------------------------------------------------------------------------------------------
# Import


def import_bvh(
    path: str | Path,
    name: str | None = None,
    fps: float = 30.0,
    start_s: float | None = None,
    end_s: float | None = None,
):
    """Read an ACCAD-skeleton BVH file and return it retargeted onto the SMPL humanoid."""

    path = Path(path)
    motion = load_bvh_motion(path, fps=fps, start_s=start_s, end_s=end_s)
    result = retarget(motion)
    meta = {
        "source_file": path.name,
        "source_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "source_fps": round(motion.source_fps, 6),
        "crop_s": [start_s, end_s],
        "first_frame_s": round(motion.start_s, 6),
        "resampled": abs(fps - motion.source_fps) > FPS_TOLERANCE * fps,
        "retarget": result.meta,
    }
    clip = clip_from_qpos(name or path.stem, result.qpos, fps, source=path.name, meta=meta)
    # clip_from_qpos re-grounds the clip; record how far (the fit keeps this near 0)
    clip.meta["reground_shift_m"] = round(float(clip.qpos[0, 2] - result.qpos[0, 2]), 6)
    return clip
