"""A seeded corpus of malformed inputs made from the shipped files, and the runner of one case.

Every case is generated at run time from the package's own data (nothing is committed):

    bvh     mutated ACCAD BVH files   -> polymimic.motion.bvh.load_bvh_motion (parse, convert,
                                         resample); every IMPORT_EVERY-th case through
                                         polymimic.motion.importer.import_file (the retarget too)
    npz     mutated AMASS exports of a shipped clip (polymimic.motion.amass.export_amass)
                                      -> polymimic.motion.importer.import_file
    clip    mutated clip files        -> polymimic.motion.clip.load_clip
    set     mutated --set strings     -> learn.config.make_config / make_distill_config
    config  mutated config.json dicts -> learn.config.config_from_dict / distill_config_from_dict

A case passes when it ends, within its time budget and the worker's address-space limit, in a
UserError of one line that names its input, or in a valid result (a clip or motion with finite
values, a sane frame rate and positions within 1 km; a config). Outcomes:

    refused       UserError, one line, names the input          (pass)
    accepted      a valid result                                (pass)
    bad_message   UserError of several lines or not naming the input
    absurd        a result with non-finite values, |position| > 1 km or an absurd frame rate
    exception:T   any other exception of type T (a traceback for the user)
    memory        MemoryError (under the worker's RLIMIT_AS)
    timeout       the case ran past its budget
    died          the worker process ended inside the case (hard watchdog, crash)

Run as a worker (tests/test_fuzz.py does): ``python fuzz_corpus.py OUT.jsonl [--start N]``
writes one JSON line per case, in corpus order.
"""

from __future__ import annotations

import argparse
import faulthandler
import io
import json
import math
import re
import resource
import signal
import tempfile
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from polymimic.configs import to_dict
from polymimic.dataset import SHIPPED_DATA
from polymimic.errors import UserError
from polymimic.learn.config import (
    DISTILL_PRESETS,
    TRAIN_PRESETS,
    config_from_dict,
    distill_config_from_dict,
    make_config,
    make_distill_config,
)
from polymimic.motion.amass import export_amass
from polymimic.motion.bvh import load_bvh_motion
from polymimic.motion.clip import Clip, clip_from_qpos, load_clip, save_clip
from polymimic.motion.importer import import_file

SEED = 15
BUDGET_S = 2.0  # per case; a full BVH import (the retarget fit) gets IMPORT_BUDGET_S
IMPORT_BUDGET_S = 10.0
HARD_TIMEOUT_S = 20.0  # the watchdog ends the worker when a case hangs inside C code
EXTRA_ADDRESS_SPACE = 1536 * 2**20  # bytes a case may map beyond the worker's own
IMPORT_EVERY = 25  # every 25th BVH case is fully imported (retarget fit included)
FULL_IMPORT_S = 1.0  # of the file's first seconds
MAX_POSITION_M = 1000.0
MAX_FPS = 1000.0
FILE_SUFFIX = {"bvh": ".bvh", "npz": ".npz", "clip": ".npz"}

RAW = SHIPPED_DATA / "raw" / "accad_female1"
BVH_SOURCES = ("Female1_A01_Stand.bvh", "Female1_B03_Walk1.bvh", "Female1_A07_Crouch.bvh")
SHORT_FRAMES = 8  # BVH sources are cut to their first frames: parsing stays milliseconds
CLIP_SOURCE = SHIPPED_DATA / "clips" / "walk.npz"
CLIP_FRAMES = 12

FRAME_COUNTS = ("1000000", "100000000", "1000000000000", "9" * 18, "1" + "0" * 30,
                "1" + "0" * 5000, "-1", "0", "1", "1e8", "8.0", "0x10", "", "8 8",
                "+8")  # fmt: skip
FRAME_TIMES = ("1e-9", "1e-5", "0.0001", "1", "1.5", "1e9", "1e300", "-0.0333", "0", "nan", "inf",
               "1/30", "", "0.0333 7", "0,0333")  # fmt: skip
CHANNEL_COUNTS = ("0", "7", "99", "1000000000", "1" + "0" * 30, "-3", "3.0", "³", "٣", "６")
ODD_DIGITS = ("³", "٣", "５", "½", "𝟑", "߃", "١٠", "Ⅷ")
ABSURD = ("1e6", "1e9", "1e30", "1e300", "-1e300", "1e308", "1e999", "-1e999", "9" * 400)
NONFINITE = ("nan", "NaN", "-nan", "inf", "-inf", "Infinity", "-infinity")


@dataclass
class Case:
    kind: str  # bvh | npz | clip | set | config
    mutation: str
    data: object  # bytes for files; list[str] for set; anything for config
    target: str = ""  # set/config: which config ("train" or "distill")
    full_import: bool = False  # bvh: run the whole importer (retarget fit) too


# --------------------------------------------------------------------------------------------
# byte-level mutations (any file kind)


def _truncate(data: bytes, rng) -> bytes:
    return data[: int(rng.integers(0, len(data)))]


def _bitflip(data: bytes, rng, n: int) -> bytes:
    buf = bytearray(data)
    for pos in rng.integers(0, len(buf), n):
        buf[pos] ^= 1 << int(rng.integers(0, 8))
    return bytes(buf)


def _splice(data: bytes, rng) -> bytes:
    """Delete, duplicate or overwrite a random run of bytes."""
    a = int(rng.integers(0, len(data)))
    b = min(len(data), a + int(rng.integers(1, 64)))
    op = int(rng.integers(0, 3))
    if op == 0:
        return data[:a] + data[b:]
    if op == 1:
        return data[:b] + data[a:b] + data[b:]
    return data[:a] + bytes(rng.integers(0, 256, b - a, dtype=np.uint8)) + data[b:]


def _byte_cases(kind: str, data: bytes, rng, counts: tuple[int, int, int]) -> list[Case]:
    n_trunc, n_flip, n_splice = counts
    cases = [Case(kind, "truncate", _truncate(data, rng)) for _ in range(n_trunc)]
    cases += [
        Case(kind, "bitflip", _bitflip(data, rng, int(rng.integers(1, 9)))) for _ in range(n_flip)
    ]
    cases += [Case(kind, "splice", _splice(data, rng)) for _ in range(n_splice)]
    junk = [
        ("empty", b""),
        ("random_bytes", bytes(rng.integers(0, 256, 2048, dtype=np.uint8))),
        ("zeros", bytes(4096)),
        ("text", b"this is not a motion file\n" * 20),
        ("utf16", "HIERARCHY\nROOT Hips\n".encode("utf-16")),
    ]
    cases += [Case(kind, name, d) for name, d in junk]
    return cases


# --------------------------------------------------------------------------------------------
# BVH


def _short_bvh(text: str, frames: int = SHORT_FRAMES) -> str:
    lines = text.splitlines()
    m = lines.index("MOTION")
    return "\n".join(lines[: m + 1] + [f"Frames: {frames}", lines[m + 2]] + lines[m + 3 :][:frames])


class _BvhText:
    """Line-level handles on a BVH text: where its header lines, CHANNELS and OFFSETs are."""

    def __init__(self, text: str):
        self.lines = text.splitlines()
        self.motion = self.lines.index("MOTION")
        self.frames_line = self.motion + 1
        self.time_line = self.motion + 2
        self.data = list(range(self.motion + 3, len(self.lines)))
        self.channels = [i for i, ln in enumerate(self.lines) if "CHANNELS" in ln]
        self.offsets = [i for i, ln in enumerate(self.lines) if "OFFSET" in ln]

    def with_line(self, i: int, line: str) -> str:
        lines = list(self.lines)
        lines[i] = line
        return "\n".join(lines) + "\n"

    def with_token(self, i: int, k: int, tok: str) -> str:
        toks = self.lines[i].split()
        toks[k % len(toks)] = tok
        return self.with_line(i, " ".join(toks))


def _nested_bvh(depth: int, channels: bool, frames: int = 2) -> str:
    """A chain of ``depth`` joints below the root, each one level deeper."""
    ch = "CHANNELS 3 Zrotation Xrotation Yrotation" if channels else ""
    head = ["HIERARCHY", "ROOT Hips", "{", "OFFSET 0 0 0",
            "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]  # fmt: skip
    body = [f"JOINT J{i}\n{{\nOFFSET 0 1 0\n{ch}" for i in range(depth)]
    tail = ["}"] * (depth + 1)
    n_ch = 6 + (3 * depth if channels else 0)
    frame = " ".join(["0"] * n_ch)
    motion = ["MOTION", f"Frames: {frames}", "Frame Time: 0.0333333"] + [frame] * frames
    return "\n".join(head + body + tail + motion) + "\n"


def _wide_bvh(count: int) -> str:
    """A root with ``count`` child joints, each with an End Site: many joints, few bytes."""
    child = "JOINT J{i}\n{{\nOFFSET 0 1 0\nEnd Site\n{{\nOFFSET 0 1 0\n}}\n}}"
    head = ["HIERARCHY", "ROOT Hips", "{", "OFFSET 0 0 0", "CHANNELS 1 Xposition"]
    joints = [child.format(i=i) for i in range(count)]
    frames = ["0"] * 200
    return "\n".join(head + joints + ["}", "MOTION", "Frames: 200", "Frame Time: 0.001"] + frames)


def _bvh_cases(rng) -> list[Case]:
    texts = [_short_bvh((RAW / name).read_text()) for name in BVH_SOURCES]
    full = (RAW / BVH_SOURCES[0]).read_text()
    cases: list[Case] = []

    def text_case(mutation: str, text: str) -> None:
        cases.append(Case("bvh", mutation, text.encode("utf-8")))

    for t in texts:
        text_case("unchanged", t)
    text_case("unchanged_full", full)
    text_case("crlf", texts[1].replace("\n", "\r\n"))
    text_case("tabs", texts[1].replace(" ", "\t"))
    text_case("bom", "\ufeff" + texts[0])
    base = texts[0].encode()
    cases += _byte_cases("bvh", base, rng, (30, 50, 30))
    cases += [Case("bvh", "truncate_full", _truncate(full.encode(), rng)) for _ in range(10)]

    for t in texts:
        b = _BvhText(t)
        for v in FRAME_COUNTS:
            text_case("frames_count", b.with_line(b.frames_line, f"Frames: {v}"))
        for v in FRAME_TIMES:
            text_case("frame_time", b.with_line(b.time_line, f"Frame Time: {v}"))
        for v in CHANNEL_COUNTS:
            i = b.channels[int(rng.integers(0, len(b.channels)))]
            text_case("channel_count", b.with_token(i, 1, v))
        for v in ("Wrotation", "xrotation", "Xposition", "Zrotation", "Xrotation,"):
            i = b.channels[int(rng.integers(1, len(b.channels)))]
            text_case("channel_name", b.with_token(i, 2, v))
        for _ in range(12):  # a non-ASCII digit in the header, the hierarchy or the frame values
            line = int(rng.choice([b.frames_line, *b.channels, *b.offsets, *b.data]))
            toks = b.lines[line].split()
            k = int(rng.integers(0, len(toks)))
            digits = [j for j, c in enumerate(toks[k]) if c.isdigit()] or [0]
            j = int(rng.choice(digits))
            odd = str(rng.choice(ODD_DIGITS))
            text_case("odd_digit", b.with_token(line, k, toks[k][:j] + odd + toks[k][j + 1 :]))
        for v in ABSURD:
            text_case("absurd_root_offset", b.with_line(b.offsets[0], f"OFFSET {v} 0 0"))
            i = b.offsets[int(rng.integers(1, len(b.offsets)))]
            text_case("absurd_offset", b.with_token(i, 2, v))
            d = int(rng.choice(b.data))
            text_case("absurd_translation", b.with_token(d, int(rng.integers(0, 3)), v))
            text_case("absurd_rotation", b.with_token(d, int(rng.integers(3, 60)), v))
        for v in NONFINITE:
            d = int(rng.choice(b.data))
            text_case("nonfinite_value", b.with_token(d, int(rng.integers(0, 60)), v))
            text_case("nonfinite_offset", b.with_token(b.offsets[2], 1, v))
        d = b.data[0]
        text_case("values_fewer", b.with_line(d, " ".join(b.lines[d].split()[:-1])))
        text_case("values_more", b.with_line(d, b.lines[d] + " 0"))
        text_case("values_many", b.with_line(d, b.lines[d] + " 0" * 200000))
        text_case("frames_dup", b.with_line(d, b.lines[d] + "\n" + b.lines[d]))
        text_case("frames_missing", b.with_line(b.data[-1], ""))
        text_case("line_dropped", b.with_line(int(rng.integers(1, b.motion)), ""))
        i = int(rng.integers(1, b.motion))
        text_case("line_dup", b.with_line(i, b.lines[i] + "\n" + b.lines[i]))
        text_case("brace_extra", b.with_line(b.motion - 1, "}\n}"))
        text_case("brace_missing", b.with_line(b.motion - 1, ""))
        text_case("two_roots", t.replace("MOTION", "ROOT Other\n{\nOFFSET 0 0 0\n}\nMOTION"))
        site = re.sub(r"End Site\s*\{", "End Site\n{\nCHANNELS 1 Xrotation", t, count=1)
        text_case("end_site_channels", site)
        text_case("dup_joint", t.replace("JOINT ToSpine", "JOINT Hips", 1))
        text_case("no_hierarchy", t.replace("HIERARCHY", "HIERARCH"))
        text_case("no_root", t.replace("ROOT", "JOINT", 1))
        text_case("no_motion", t.replace("MOTION", "MOTON"))
        text_case("motion_twice", t + "\nMOTION\n")
        text_case("motion_only", "\n".join(b.lines[b.motion :]))
        text_case("hierarchy_only", "\n".join(b.lines[: b.motion]))
        text_case("nul_byte", t.replace("OFFSET", "OFF\x00SET", 1))
    for depth in (50, 300, 2000, 5000, 50000):
        text_case("deep_nesting", _nested_bvh(depth, channels=True))
        text_case("deep_nesting_no_channels", _nested_bvh(depth, channels=False))
    text_case("deep_braces", "HIERARCHY\nROOT Hips\n" + "{\n" * 100000 + "MOTION\n")
    for count in (100, 5000, 100000):
        text_case("wide_end_sites", _wide_bvh(count))
    cases.append(Case("bvh", "latin1", texts[0].replace("Hips", "Hüfte").encode("latin-1")))
    for i, case in enumerate(cases):
        case.full_import = i % IMPORT_EVERY == 0
    # a root translation channel set on every frame, through the whole importer (the fit too)
    b = _BvhText(texts[1])
    for col, v in ((0, "1e300"), (2, "1e300"), (0, "1e30"), (0, "5e4"), (1, "-9e4"), (2, "9e4")):
        lines = list(b.lines)
        for d in b.data:
            toks = lines[d].split()
            toks[col] = v
            lines[d] = " ".join(toks)
        text = "\n".join(lines) + "\n"
        cases.append(Case("bvh", "root_translation_all_frames", text.encode(), full_import=True))
    return cases


# --------------------------------------------------------------------------------------------
# npz (AMASS exports) and clip files


def _short_clip() -> Clip:
    src = load_clip(CLIP_SOURCE)
    return clip_from_qpos("walk", src.qpos[:CLIP_FRAMES], src.fps, source="walk.npz")


def _npz_bytes(arrays: dict, compressed: bool = False) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


def _npy_member(header: str, payload: bytes) -> bytes:
    """A .npy file with a hand-written header dict (may lie about shape or dtype)."""
    text = header.encode("latin-1")
    size = 2 if len(text) < 60000 else 4  # format 1.0 or, for long headers, 2.0
    pad = 64 - (8 + size + len(text) + 1) % 64
    text += b" " * pad + b"\n"
    version = bytes([1 if size == 2 else 2, 0])
    return b"\x93NUMPY" + version + len(text).to_bytes(size, "little") + text + payload


def _zip_members(members: dict[str, bytes], compression=zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _array_cases(kind: str, arrays: dict, rng, compressed: bool) -> list[Case]:
    """Mutations of the arrays of an npz: keys removed, shapes, dtypes and values changed."""
    cases = []

    def add(mutation: str, changed: dict) -> None:
        cases.append(Case(kind, mutation, _npz_bytes(changed, compressed)))

    for key in arrays:
        add(f"missing_{key}", {k: v for k, v in arrays.items() if k != key})
    add("extra_keys", {**arrays, "dmpls": np.zeros((3, 8)), "x": np.array("y")})
    add("no_keys", {})
    numeric = [k for k, v in arrays.items() if v.dtype.kind in "fb" and v.size > 1]
    for key in numeric:
        a = arrays[key]
        T = a.shape[0]
        variants = {
            "shape_1d": a.reshape(-1),
            "shape_3d": a[..., None],
            "shape_cols": a[:, : max(1, a.shape[1] // 2)] if a.ndim > 1 else a[:1],
            "shape_frames": a[: T // 2],
            "shape_empty": a[:0],
            "shape_one": a[:1],
            "shape_transposed": a.T,
            "dtype_int": a.astype(np.int64),
            "dtype_bool": a > 0,
            "dtype_complex": a.astype(np.complex128),
            "dtype_str": a.astype(str),
            "dtype_float16": a.astype(np.float16),
            "dtype_object": a.astype(object),
            "dtype_bigendian": a.astype(">f8"),
            "fortran": np.asfortranarray(a),
        }
        for name, v in variants.items():
            add(f"{key}_{name}", {**arrays, key: v})
        for v in ABSURD[:6] + ("nan", "inf"):
            b = a.copy()
            idx = tuple(int(rng.integers(0, s)) for s in b.shape)
            b[idx] = float(v)
            add(f"{key}_value_{v}", {**arrays, key: b})
        add(f"{key}_scaled_1e6", {**arrays, key: a * 1e6})
    return cases


def _header_cases(kind: str, arrays: dict, key: str) -> list[Case]:
    """npz members whose .npy header lies about the array's shape or dtype."""
    a = arrays[key]
    payload = np.ascontiguousarray(a).tobytes()
    others = {f"{k}.npy": _npy_member_of(v) for k, v in arrays.items() if k != key}
    cases = []
    rows, cols = a.shape

    def npy_header(shape: tuple, descr: str = "'<f8'") -> str:
        return f"{{'descr': {descr}, 'fortran_order': False, 'shape': {shape!r}, }}"

    headers = {
        "huge_rows": npy_header((10**12, cols)),
        "huge_1d": npy_header((10**9,)),
        "overflow": npy_header((2**62, 2**62)),
        "negative": npy_header((-5, cols)),
        "zero_itemsize": npy_header((10**12,), "'|S0'"),
        "void": npy_header(a.shape, "'|V8'"),
        "object": npy_header(a.shape, "'|O'"),
        "bad_descr": npy_header(a.shape, "'<x9'"),
        "fewer_bytes": npy_header((rows * 2, cols)),
        "structured": npy_header((rows, cols // 2), "[('a', '<f8'), ('b', '<f8')]"),
        "not_a_dict": "[1, 2, 3]",
        "garbage": "{'descr': '<f8', 'shape': (((((",
    }
    for name, header in headers.items():
        member = _npy_member(header, payload)
        cases.append(Case(kind, f"header_{name}", _zip_members({**others, f"{key}.npy": member})))
    long_header = _npy_member("{'descr': '<f8', " + " " * 200000 + "}", payload)
    cases.append(Case(kind, "header_long", _zip_members({**others, f"{key}.npy": long_header})))
    # a member of 64 MiB of zeros compressed to about 64 KiB: its shape disagrees with the rest
    bomb = _npy_member(npy_header((2**23,)), bytes(2**26))
    members = {**others, f"{key}.npy": bomb}
    cases.append(Case(kind, "zip_bomb", _zip_members(members, zipfile.ZIP_DEFLATED)))
    return cases


def _npy_member_of(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _npz_cases(rng) -> list[Case]:
    with tempfile.TemporaryDirectory() as tmp:
        path = export_amass(_short_clip(), Path(tmp) / "walk_poses.npz")
        data = path.read_bytes()
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    cases = [Case("npz", "unchanged", data)]
    cases += _byte_cases("npz", data, rng, (25, 60, 20))
    cases += _array_cases("npz", arrays, rng, compressed=False)
    for v in (1e-3, 1e-300, 0.0, -30.0, 0.5, 1.0, 1000.0, 1001.0, 1e5, 1e308, math.nan, math.inf):
        cases.append(
            Case("npz", "framerate", _npz_bytes({**arrays, "mocap_framerate": np.array(v)}))
        )
    for v in (np.array(30), np.array(True), np.array(30 + 1j), np.array("30"), np.array(b"30"),
              np.array([30.0, 60.0]), np.array([[30.0]]), np.zeros(0), np.array(30, np.float16),
              np.array(30.0).astype(object)):  # fmt: skip
        cases.append(Case("npz", "framerate_type", _npz_bytes({**arrays, "mocap_framerate": v})))
    smplx = {
        "root_orient": arrays["poses"][:, :3],
        "pose_body": arrays["poses"][:, 3:66],
        "trans": arrays["trans"],
        "mocap_frame_rate": arrays["mocap_framerate"],
    }
    cases.append(Case("npz", "smplx", _npz_bytes(smplx)))
    cases += [
        Case("npz", f"smplx_{c.mutation}", c.data)
        for c in _array_cases("npz", smplx, rng, compressed=False)[::3]
    ]
    for key in ("poses", "trans"):
        cases += _header_cases("npz", arrays, key)
    single = io.BytesIO()
    np.save(single, arrays["poses"])
    cases.append(Case("npz", "single_npy", single.getvalue()))
    cases.append(Case("npz", "pickle_npz", _npz_bytes({**arrays, "poses": np.array([{}], object)})))
    return cases


def _clip_cases(rng) -> list[Case]:
    clip = _short_clip()
    with tempfile.TemporaryDirectory() as tmp:
        path = save_clip(clip, Path(tmp) / "walk.npz")
        data = path.read_bytes()
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta_json"]))
    cases = [Case("clip", "unchanged", data)]
    cases += _byte_cases("clip", data, rng, (15, 40, 10))
    cases += _array_cases("clip", arrays, rng, compressed=True)[::2]
    metas = {
        "meta_not_json": "{not json",
        "meta_list": "[1, 2]",
        "meta_null": "null",
        "meta_deep": "[" * 100000 + "]" * 100000,
        "meta_no_name": json.dumps({k: v for k, v in meta.items() if k != "name"}),
        "meta_no_fps": json.dumps({k: v for k, v in meta.items() if k != "fps"}),
        "meta_no_version": json.dumps({k: v for k, v in meta.items() if k != "format_version"}),
    }
    for field, values in {
        "fps": ["fast", None, [30], 0, -30, 1e-300, 1e300, "NaN", 1e5],
        "name": [None, 7, ["walk"], {"a": 1}],
        "format_version": [2, "1", None, 1.0],
        "body_names": [None, "Pelvis", [1, 2]],
        "source": [None, 3],
    }.items():
        for v in values:
            metas[f"meta_{field}_{v!r}"[:60]] = json.dumps({**meta, field: v})
    for name, text in metas.items():
        changed = {**arrays, "meta_json": np.array(text)}
        cases.append(Case("clip", name, _npz_bytes(changed, compressed=True)))
    return cases


# --------------------------------------------------------------------------------------------
# configs


SET_BASES = {
    "train": ["ppo.actor_lr=3e-4", "clips=walk,crawl", "policy.actor_hidden=512,256",
              "env.reward.w_gp=0.6", "num_envs=64", "stop_on_success=false", "ppo.desired_kl=none",
              "max_minutes=1.5", "seed=3", "env.action_mode=residual"],
    "distill": ["lr=1e-4", "dagger_ratio=0.5", "experts={'walk': 'walk.pt'}", "epochs=3",
                "env.start_prob=0.5", "clips=walk"],
}  # fmt: skip
SET_VALUES = (
    ["", "none", "true", "maybe", "-1", "0", "1e308", "-1e308", "1e999", "9" * 5000, "0x10",
     "1_000", "[1, [2]]", "[" * 5000, "(" * 200 + ")" * 200, "{'a': {'b': {}}}", "{1: 2}",
     "'x'" * 1000, "a" * 100000, "\x00", "walk,,crawl", ",", "[]", "()", "{}", "__import__('os')"]
    + list(ODD_DIGITS) + list(NONFINITE)
)  # fmt: skip


def _set_cases(rng) -> list[Case]:
    cases = []
    for target, bases in SET_BASES.items():
        for base in bases:
            cases.append(Case("set", "unchanged", [base], target))
        for _ in range(len(SET_VALUES) * 2):
            key = str(rng.choice(bases)).split("=")[0]
            cases.append(Case("set", "value", [f"{key}={rng.choice(SET_VALUES)}"], target))
        for _ in range(12):
            base = str(rng.choice(bases))
            digits = [j for j, c in enumerate(base) if c.isdigit()] or [len(base) - 1]
            j = int(rng.choice(digits))
            odd = str(rng.choice(ODD_DIGITS))
            cases.append(Case("set", "odd_digit", [base[:j] + odd + base[j + 1 :]], target))
        for text in ("ppo", "=1", "ppo.=1", ".ppo=1", "ppo..actor_lr=1", "ppo=1", "nofield=1",
                     "ppo.actor_lr.x=1", "env=residual", "a" * 10000 + "=1", "." * 5000 + "=1",
                     "ppo.actor_lr==1", "ppo.actor_lr=1=2", " = "):  # fmt: skip
            cases.append(Case("set", "key", [text], target))
    return cases


JUNK_VALUES = (None, "", "x", [], {}, [1, 2], {"a": 1}, 1e308, -1.0, math.nan, math.inf, True,
               0, 10**400, [[[[[]]]]], "1e-3", [None], {"ppo": 1})  # fmt: skip


def _leaves(d: dict, prefix=()) -> list[tuple]:
    out = []
    for k, v in d.items():
        out += _leaves(v, prefix + (k,)) if isinstance(v, dict) and v else [prefix + (k,)]
    return out


def _with(d: dict, path: tuple, value, delete: bool = False) -> dict:
    d = json.loads(json.dumps(d))
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    if delete:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    return d


def _config_cases(rng) -> list[Case]:
    cases = []
    bases = {"train": to_dict(TRAIN_PRESETS["cpu"]), "distill": to_dict(DISTILL_PRESETS["cpu"])}
    for target, base in bases.items():
        leaves = _leaves(base)
        sections = [p for p in {leaf[:-1] for leaf in leaves} if p]
        cases.append(Case("config", "unchanged", base, target))
        cases.append(Case("config", "empty", {}, target))
        for _ in range(45):
            path = leaves[int(rng.integers(0, len(leaves)))]
            value = JUNK_VALUES[int(rng.integers(0, len(JUNK_VALUES)))]
            cases.append(Case("config", "leaf_value", _with(base, path, value), target))
        for _ in range(6):
            path = leaves[int(rng.integers(0, len(leaves)))]
            cases.append(Case("config", "leaf_missing", _with(base, path, None, True), target))
        for path in sections:
            for value in ("residual", 3, None, [1, 2]):
                cases.append(Case("config", "section_value", _with(base, path, value), target))
        deep: dict = {}
        for _ in range(5000):
            deep = {"env": deep}
        cases.append(Case("config", "deep", deep, target))
        cases.append(Case("config", "unknown_key", {**base, "surprise": 1}, target))
        for top in ([base], "config", None, 3, [[]]):
            cases.append(Case("config", "top_level", top, target))
    return cases


def corpus(seed: int = SEED) -> list[Case]:
    rng = np.random.default_rng(seed)
    return (
        _bvh_cases(rng) + _npz_cases(rng) + _clip_cases(rng) + _set_cases(rng)
        + _config_cases(rng)
    )  # fmt: skip


# --------------------------------------------------------------------------------------------
# running a case


class _Timeout(BaseException):
    """Raised by the alarm; a BaseException so that no `except Exception` in the code under
    test can swallow it."""


def _alarm(signum, frame):
    raise _Timeout


def _judge_motion(m) -> str | None:
    arrays = (m.local_pos, m.local_rot, m.offsets)
    if not all(np.isfinite(a).all() for a in arrays):
        return "non-finite values"
    if not (0 < m.fps <= MAX_FPS * 10 and m.num_frames >= 2):
        return f"fps {m.fps}, {m.num_frames} frames"
    if np.abs(m.fk()[0]).max() > MAX_POSITION_M:
        return "a joint further than 1 km"
    return None


def _judge_clip(c: Clip) -> str | None:
    arrays = (c.qpos, c.qvel, c.body_pos, c.body_quat, c.body_lin_vel, c.body_ang_vel)
    if not all(np.isfinite(a).all() for a in arrays):
        return "non-finite values"
    if not (0 < c.fps <= MAX_FPS and c.num_frames >= 2):
        return f"fps {c.fps}, {c.num_frames} frames"
    if np.abs(c.body_pos).max() > MAX_POSITION_M:
        return "a body further than 1 km"
    return None


def _judge_config(cfg) -> str | None:
    try:
        json.dumps(to_dict(cfg), allow_nan=False)
    except ValueError:
        return "a non-finite number"
    return None


def _run(case: Case, path: Path | None):
    """The entry point of the case's kind -> a reason the result is absurd, or None."""
    if case.kind == "bvh":
        problem = _judge_motion(load_bvh_motion(path))
        if problem is None and case.full_import:  # the first second: the fit stays short
            problem = _judge_clip(import_file(path, end_s=FULL_IMPORT_S))
        return problem
    if case.kind == "npz":
        return _judge_clip(import_file(path))
    if case.kind == "clip":
        return _judge_clip(load_clip(path))
    if case.kind == "set":
        return _judge_config((make_config if case.target == "train" else make_distill_config)(
            "cpu", case.data
        ))  # fmt: skip
    if case.kind == "config":
        read = config_from_dict if case.target == "train" else distill_config_from_dict
        return _judge_config(read(case.data))
    raise ValueError(case.kind)


def _message_problem(case: Case, msg: str, path: Path | None) -> str | None:
    if "\n" in msg or "\r" in msg:
        return "several lines"
    if not msg.strip():
        return "empty"
    if path is not None and str(path) not in msg:
        return "does not name the file"
    if case.kind == "set" and not msg.startswith("--set"):
        return "does not name the override"
    return None


def run_case(case: Case, workdir: Path) -> dict:
    path = None
    if case.kind in FILE_SUFFIX:
        path = workdir / f"case{FILE_SUFFIX[case.kind]}"
        path.write_bytes(case.data)
    budget = IMPORT_BUDGET_S if case.full_import or case.kind == "npz" else BUDGET_S
    detail = ""
    t0 = time.perf_counter()
    signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, budget)
    faulthandler.dump_traceback_later(HARD_TIMEOUT_S, exit=True)
    try:
        try:
            problem = _run(case, path)
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            faulthandler.cancel_dump_traceback_later()
        outcome, detail = ("absurd", problem) if problem else ("accepted", "")
    except _Timeout:
        outcome = "timeout"
    except MemoryError as e:
        outcome, detail = "memory", str(e)[:200]
    except UserError as e:
        detail = str(e)
        problem = _message_problem(case, detail, path)
        outcome = "refused" if problem is None else "bad_message"
        detail = detail if problem is None else f"{problem}: {detail}"
    except Exception as e:  # every other exception is a failure of the code under test
        outcome, detail = f"exception:{type(e).__name__}", str(e)
    finally:
        if path is not None:
            path.unlink(missing_ok=True)
    return {
        "kind": case.kind,
        "mutation": case.mutation,
        "outcome": outcome,
        "detail": detail[:300],
        "seconds": round(time.perf_counter() - t0, 4),
    }


PASSING = ("refused", "accepted")


def _limit_address_space() -> None:
    with open("/proc/self/status") as f:
        vm = next(int(ln.split()[1]) * 1024 for ln in f if ln.startswith("VmSize:"))
    limit = vm + EXTRA_ADDRESS_SPACE
    resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="JSON lines, one per case (appended)")
    ap.add_argument("--start", type=int, default=0, help="first case index")
    ap.add_argument("--seed", type=int, default=SEED)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    cases = corpus(args.seed)
    _limit_address_space()
    with tempfile.TemporaryDirectory() as tmp, open(args.out, "a") as out:
        if args.start == 0:
            out.write(json.dumps({"cases": len(cases)}) + "\n")
            out.flush()
        for i in range(args.start, len(cases)):
            # the case's index first: when the worker dies inside it, the parent knows which
            out.write(json.dumps({"start": i}) + "\n")
            out.flush()
            result = run_case(cases[i], Path(tmp))
            out.write(json.dumps({"i": i, **result}) + "\n")
            out.flush()


if __name__ == "__main__":
    main()
