"""BVH parser, forward kinematics, axis conversion, crop/resample and bad-input handling."""

import sys
import time
import tracemalloc

import numpy as np
import pytest
import torch

from polymimic.cli import main
from polymimic.dataset import SHIPPED_DATA
from polymimic.errors import UserError
from polymimic.motion import importer
from polymimic.motion.bvh import crop_resample, parse_bvh_text, read_bvh, to_motion
from polymimic.motion.importer import import_file, import_paths

RAW = SHIPPED_DATA / "raw" / "accad_female1"

# Root OFFSET is deliberately non-zero: it must be ignored. Chest uses BVH's usual
# Z X Y channel order, Arm uses X Y Z. Values in cm and degrees.
SMALL = """HIERARCHY
ROOT Hips
{
  OFFSET 50 60 70
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Arm
    {
      OFFSET 10 0 0
      CHANNELS 3 Xrotation Yrotation Zrotation
      End Site
      {
        OFFSET 5 0 0
      }
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.5
1 2 3 0 0 0 0 0 0 0 0 0
0 0 0 0 0 90 0 90 0 0 0 0
0 0 0 0 0 0 90 90 0 0 90 0
"""

# Expected world positions, MuJoCo frame (x fwd = file z, y left = file x, z up = file y), m.
# f0: only the root translation (1, 2, 3) cm -> (0.03, 0.01, 0.02); bones up then left.
# f1: root Ry(90), chest Rx(90): arm offset Ry Rx (10,0,0) = (0,0,-10) in the file frame.
# f2: chest Rz(90) Rx(90) (listed Z then X), arm Ry(90): end offset Rz Rx Ry (5,0,0) = (-5,0,0).
EXPECTED = np.array(
    [
        [[0.03, 0.01, 0.02], [0.03, 0.01, 0.12], [0.03, 0.11, 0.12], [0.03, 0.16, 0.12]],
        [[0.0, 0.0, 0.0], [0.0, 0.0, 0.10], [-0.10, 0.0, 0.10], [-0.15, 0.0, 0.10]],
        [[0.0, 0.0, 0.0], [0.0, 0.0, 0.10], [0.0, 0.0, 0.20], [0.0, -0.05, 0.20]],
    ]
)


def test_parse_hierarchy_and_motion():
    bvh = parse_bvh_text(SMALL, "small.bvh")
    skel = bvh.skeleton
    assert skel.names == ["Hips", "Chest", "Arm", "Arm_End"]
    assert skel.parents.tolist() == [-1, 0, 1, 2]
    assert skel.channels[2] == ["Xrotation", "Yrotation", "Zrotation"]
    assert skel.channels[3] == []
    assert skel.num_channels == 12
    assert bvh.values.shape == (3, 12)
    assert bvh.frame_time == 0.5
    np.testing.assert_allclose(skel.offsets[3], [5, 0, 0])


def test_fk_positions_channel_order_and_axes():
    motion = to_motion(parse_bvh_text(SMALL, "small.bvh"))
    assert motion.fps == 2.0
    pos, rot = motion.fk()
    np.testing.assert_allclose(pos, EXPECTED, atol=1e-12)
    # a yaw about the file's up axis (y) is a yaw about MuJoCo's z
    rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(rot[1, 0], rz90, atol=1e-12)
    # world rotations stay proper rotations
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)


def test_root_offset_is_ignored():
    other = SMALL.replace("OFFSET 50 60 70", "OFFSET -300 90 301")
    a = to_motion(parse_bvh_text(SMALL)).fk()[0]
    b = to_motion(parse_bvh_text(other)).fk()[0]
    np.testing.assert_array_equal(a, b)


def test_accad_file_standing_height():
    motion = to_motion(read_bvh(RAW / "Female1_A01_Stand.bvh"))
    pos, _ = motion.fk()
    z = pos[..., 2]
    assert motion.names[0] == "Hips" and len(motion.names) == 27  # 22 joints + 5 End Sites
    assert 0.98 < z[:, 0].mean() < 1.01  # hips
    assert 1.56 < z[:, motion.index("Head")].mean() < 1.60


LINEAR = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  End Site
  {
    OFFSET 0 0 10
  }
}
MOTION
Frames: 5
Frame Time: 0.1
0 0 0 0 0 0
10 0 0 0 0 10
20 0 0 0 0 20
30 0 0 0 0 30
40 0 0 0 0 40
"""


def test_resample_slerps_and_lerps():
    motion = to_motion(parse_bvh_text(LINEAR))
    up = crop_resample(motion, fps=20.0)
    assert up.num_frames == 9 and up.fps == 20.0
    pos, rot = up.fk()
    # root x (file) is MuJoCo y: 5 cm per output frame
    np.testing.assert_allclose(pos[:, 0, 1], np.arange(9) * 0.05, atol=1e-12)
    yaw = np.degrees(np.arctan2(rot[:, 0, 1, 0], rot[:, 0, 0, 0]))
    np.testing.assert_allclose(yaw, np.arange(9) * 5.0, atol=1e-9)


def test_crop_at_source_rate_picks_frames():
    motion = to_motion(parse_bvh_text(LINEAR))
    cut = crop_resample(motion, fps=10.0, start_s=0.1, end_s=0.3)
    assert cut.num_frames == 3 and cut.start_s == pytest.approx(0.1)
    np.testing.assert_allclose(cut.fk()[0][:, 0, 1], [0.1, 0.2, 0.3], atol=1e-12)
    with pytest.raises(UserError, match="outside the clip"):
        crop_resample(motion, fps=10.0, start_s=5.0)
    with pytest.raises(UserError, match="not after the start"):
        crop_resample(motion, fps=10.0, start_s=0.2, end_s=0.1)


def _cut_lines(text, n):
    return "\n".join(text.splitlines()[:-n]) + "\n"


BAD_CASES = {
    "truncated": (_cut_lines(SMALL, 1), "truncated"),
    "fewer_values": (SMALL.replace("0 0 0 0 0 90 0 90 0 0 0 0", "0 0 0 0 0 90 0 90"), "fewer"),
    "malformed": (SMALL.replace("1 2 3 0", "1 2 3.0.1 0"), "malformed number '3.0.1'"),
    "no_motion": (SMALL.split("MOTION")[0], "missing MOTION"),
    "nan": (SMALL.replace("1 2 3 0", "1 nan 3 0"), "NaN"),
    "zero_frame_time": (SMALL.replace("Frame Time: 0.5", "Frame Time: 0"), "Frame Time"),
    "negative_frame_time": (SMALL.replace("Frame Time: 0.5", "Frame Time: -0.1"), "Frame Time"),
    "zero_frames": (SMALL.split("Frames:")[0] + "Frames: 0\nFrame Time: 0.5\n", "zero frames"),
    "bad_offset": (SMALL.replace("OFFSET 10 0 0", "OFFSET 10 x 0"), "malformed number 'x'"),
    "cut_hierarchy": ("\n".join(SMALL.splitlines()[:8]), "missing MOTION"),
    "not_accad": (SMALL, "not the ACCAD skeleton"),
    # declared sizes, odd digits and absurd numbers: each refused before it is used
    "huge_frames": (SMALL.replace("Frames: 3", "Frames: 1000000000000"), "only 3 frame lines"),
    "many_digit_frames": (SMALL.replace("Frames: 3", "Frames: 1" + "0" * 5000), "frame count"),
    "odd_digit_frames": (SMALL.replace("Frames: 3", "Frames: ³"), "malformed frame count '³'"),
    "odd_digit_channels": (SMALL.replace("CHANNELS 3 X", "CHANNELS ٣ X"), "count '٣'"),
    "odd_digit_value": (SMALL.replace("1 2 3 0", "1 2 ٣ 0"), "malformed number '٣'"),
    "huge_channel_count": (SMALL.replace("CHANNELS 3 X", "CHANNELS 1000000000 X"), "0 to 6"),
    "twice_channel": (
        SMALL.replace("Xrotation Yrotation Zrotation", "Xrotation Xrotation Zrotation"),
        "'Xrotation' appears twice",
    ),  # fmt: skip
    "tiny_frame_time": (SMALL.replace("Frame Time: 0.5", "Frame Time: 1e-9"), "[0.0001, 1] s"),
    "huge_frame_time": (SMALL.replace("Frame Time: 0.5", "Frame Time: 1e9"), "[0.0001, 1] s"),
    "huge_root_offset": (SMALL.replace("OFFSET 50 60 70", "OFFSET 1e8 60 70"), "more than 1 km"),
    "huge_translation": (SMALL.replace("1 2 3 0", "1e8 2 3 0"), "translation of frame 0"),
    "huge_rotation": (SMALL.replace("0 0 0 0 0 90", "0 0 0 0 0 1e300"), "rotation of frame 1"),
    "end_site_joint": (SMALL.replace("OFFSET 5 0 0", "OFFSET 5 0 0\nJOINT X"), "only an OFFSET"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_names_file_and_writes_nothing(tmp_path, case):
    text, needle = BAD_CASES[case]
    src = tmp_path / "in" / f"{case}.bvh"
    src.parent.mkdir()
    src.write_text(text)
    out = tmp_path / "out"
    with pytest.raises(UserError) as err:
        import_paths([src], out)
    msg = str(err.value)
    assert msg.startswith(str(src)), msg
    assert needle in msg, msg
    assert not out.exists() or not any(out.iterdir())


def _walk_snippet(frames: int = 8) -> str:
    """The first frames of the shipped walk take: a good ACCAD BVH that imports in moments."""
    lines = (RAW / "Female1_B03_Walk1.bvh").read_text().splitlines()
    m = lines.index("MOTION")
    return "\n".join(lines[: m + 1] + [f"Frames:\t{frames}", lines[m + 2]]
                     + lines[m + 3 : m + 3 + frames]) + "\n"  # fmt: skip


def test_nothing_written_when_any_input_is_bad(tmp_path):
    """A good ACCAD snippet sorted before a bad file: the import fails and writes no file."""
    src = tmp_path / "in"
    src.mkdir()
    (src / "a_good.bvh").write_text(_walk_snippet())
    (src / "b_bad.bvh").write_text(BAD_CASES["nan"][0])
    out = tmp_path / "out"
    with pytest.raises(UserError, match="b_bad.bvh: NaN"):
        import_paths([src], out)
    assert not out.exists() or not any(out.iterdir())


def test_keep_going_writes_the_good_sources_and_lists_each_bad_one(tmp_path, capsys, monkeypatch):
    """Good, corrupt, good, a name clash: --keep-going writes both good clips, names each
    failure on one line and exits 2; on a terminal a bar shows the files and the frame rate."""
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    src = tmp_path / "in"
    (src / "sub").mkdir(parents=True)
    (src / "a_good.bvh").write_text(_walk_snippet())
    (src / "b_bad.bvh").write_text(BAD_CASES["truncated"][0])
    (src / "c_good.bvh").write_text(_walk_snippet(6))
    (src / "sub" / "a_good.bvh").write_text(_walk_snippet())  # the same clip name again
    out = tmp_path / "out"
    assert main(["motions", "import", str(src), "--out", str(out), "--keep-going"]) == 2
    captured = capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == ["a_good.npz", "c_good.npz"]
    assert captured.out.splitlines() == [
        f"wrote {out / 'a_good.npz'}",
        f"wrote {out / 'c_good.npz'}",
    ]
    failures = [line for line in captured.err.splitlines() if line.startswith("polymimic: failed")]
    assert len(failures) == 2
    assert f"{src / 'b_bad.bvh'}: " in failures[0] and "truncated" in failures[0]
    assert "name clash" in failures[1] and str(src / "sub" / "a_good.bvh") in failures[1]
    assert "polymimic: error: 2 source(s) failed to import" in captured.err
    assert "c_good.bvh" in captured.err and "frames/s" in captured.err  # the bar
    # without --keep-going the same folder writes nothing; off a terminal, no bar
    monkeypatch.undo()
    assert main(["motions", "import", str(src), "--out", str(tmp_path / "none")]) == 2
    assert not (tmp_path / "none").exists() or not any((tmp_path / "none").iterdir())
    assert capsys.readouterr().err.startswith(f"polymimic: error: {src / 'b_bad.bvh'}: ")


def test_keep_going_records_an_internal_error_and_goes_on(tmp_path, monkeypatch):
    src = tmp_path / "in"
    src.mkdir()
    for name in ("a", "b"):
        (src / f"{name}.bvh").write_text(_walk_snippet())
    real = importer.import_clips

    def crash_on_a(path, *args, **kwargs):
        if path.stem == "a":
            raise RuntimeError("boom")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(importer, "import_clips", crash_on_a)
    result = import_paths([src], tmp_path / "out", keep_going=True)
    assert [p.name for p in result.written] == ["b.npz"]
    assert result.failed == [(src / "a.bvh", "internal error: RuntimeError: boom")]
    with pytest.raises(RuntimeError, match="boom"):  # the all-or-nothing rule
        import_paths([src], tmp_path / "out2")


def _nested(depth: int) -> str:
    joints = "".join(f"JOINT J{i}\n{{\nOFFSET 0 1 0\n" for i in range(depth)) + "}\n" * depth
    return SMALL.replace("  JOINT Chest", joints + "  JOINT Chest")


def test_deep_hierarchy_gives_one_line():
    parse_bvh_text(_nested(150))  # deeper than any real skeleton, still read
    with pytest.raises(UserError, match="nested more than 200 deep"):
        parse_bvh_text(_nested(5000), "deep.bvh")


def test_huge_declared_frame_count_fails_fast_in_bounded_memory(tmp_path):
    """A 1 KB file claiming 10^12 frames: refused in milliseconds, allocating kilobytes."""
    path = tmp_path / "liar.bvh"
    path.write_text(SMALL.replace("Frames: 3", "Frames: 1000000000000"))
    assert path.stat().st_size < 1024
    tracemalloc.start()
    t0 = time.perf_counter()
    with pytest.raises(UserError, match="Frames says 1000000000000 but only 3"):
        read_bvh(path)
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert seconds < 0.5 and peak < 2**20, (seconds, peak)


def test_byte_order_mark_and_crlf_are_read(tmp_path):
    path = tmp_path / "windows.bvh"
    path.write_bytes(b"\xef\xbb\xbf" + SMALL.replace("\n", "\r\n").encode())
    np.testing.assert_array_equal(read_bvh(path).values, parse_bvh_text(SMALL).values)


def test_output_rate_is_bounded():
    motion = to_motion(parse_bvh_text(LINEAR, "linear.bvh"))
    for fps in (0.0, 1e5, float("nan")):
        with pytest.raises(UserError, match="linear.bvh: output frame rate must be 1 to 1000 Hz"):
            crop_resample(motion, fps=fps)


def test_numerical_failure_of_the_fit_gives_one_line(tmp_path, monkeypatch):
    lines = (RAW / "Female1_A01_Stand.bvh").read_text().splitlines()
    m = lines.index("MOTION")
    src = tmp_path / "stand.bvh"
    src.write_text("\n".join(lines[: m + 1] + ["Frames: 4", lines[m + 2]] + lines[m + 3 : m + 7]))

    def not_positive_definite(*args, **kwargs):
        raise torch.linalg.LinAlgError("linalg.cholesky: The factorization could not be completed")

    from polymimic.motion import retarget

    monkeypatch.setattr(retarget, "fit", not_positive_definite)  # whatever solver it uses
    with pytest.raises(UserError, match="retarget fit failed numerically") as e:
        import_file(src)
    assert str(e.value).startswith(f"{src}: ") and "\n" not in str(e.value)
