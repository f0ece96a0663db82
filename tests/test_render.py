"""Headless rendering: tiny videos and frames of a synthetic clip (no clip files needed)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import PIL.Image
import pytest

from polymimic.errors import UserError
from polymimic.viz import render

W, H = 160, 120


@pytest.fixture(scope="module")
def backend():
    try:
        return render.gl_backend()
    except render.RenderError as e:
        pytest.skip(f"no OpenGL backend for headless rendering: {e}")


@pytest.fixture(scope="module")
def clip():
    return render.demo_clip(num_frames=10, fps=30.0)


def warm_pixels(img: np.ndarray) -> int:
    """Pixels of the humanoid's skin colour (rgba 0.8 0.6 0.4): red well above blue."""
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int(np.sum((r > 60) & (r - b > 40) & (g > b)))


def green_pixels(img: np.ndarray) -> int:
    """Pixels tinted by the translucent green ghost."""
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int(np.sum((g - r > 30) & (g - b > 20)))


def centre(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    return img[h // 8 : h - h // 8, w // 4 : w - w // 4]


def test_reference_mp4_reads_back(backend, clip, tmp_path):
    import imageio_ffmpeg

    out = tmp_path / "walk.mp4"
    info = render.render_reference(clip, out, width=W, height=H)
    assert info["path"] == str(out) and out.is_file()
    assert info["bytes"] == out.stat().st_size > 0
    assert (info["frames"], info["width"], info["height"], info["fps"]) == (10, W, H, 30.0)
    assert info["seconds"] == pytest.approx(10 / 30)
    assert info["backend"] == backend
    assert [p.name for p in tmp_path.iterdir()] == ["walk.mp4"]  # no temp file left

    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    assert meta["codec"] == "h264"
    assert meta["pix_fmt"].startswith("yuv420p")
    assert tuple(meta["size"]) == (W, H)
    assert meta["fps"] == pytest.approx(30.0)
    frames = [np.frombuffer(f, np.uint8).reshape(H, W, 3) for f in reader]
    assert len(frames) == 10
    assert frames[5].std() > 10  # not a blank picture
    assert warm_pixels(centre(frames[5])) > 50  # the humanoid survives encoding


def test_humanoid_visible_in_centre(backend, clip):
    qpos = clip.qpos.copy()
    info = render.render_rollout(qpos, None, None, fps=30, width=W, height=H, return_frames=True)
    images = info["images"]
    assert images.shape == (10, H, W, 3) and images.dtype == np.uint8
    assert info["path"] is None and info["bytes"] is None
    img = images[0]
    assert img.std() > 10
    inside = warm_pixels(centre(img))
    assert inside > 0.02 * centre(img).shape[0] * centre(img).shape[1]
    # Control: the same render with the humanoid sunk 5 m under the floor shows none of it.
    qpos[:, 2] -= 5.0
    hidden = render.render_rollout(qpos, None, None, 30, W, H, return_frames=True)["images"][0]
    assert warm_pixels(hidden) < 0.05 * inside
    assert hidden.std() > 5  # floor and sky still drawn


def test_ghost_and_labels(backend, clip):
    ref = clip.qpos[:3]
    sim = ref.copy()
    sim[:, 1] -= 0.7  # simulated body a little nearer the camera than its reference
    labels = ["gt_err 0.700 m"] * 3
    with_ghost = render.render_rollout(
        sim, ref, None, 30, W, H, labels=labels, title="test", return_frames=True
    )["images"][0]
    alone = render.render_rollout(sim, None, None, 30, W, H, return_frames=True)["images"][0]
    assert green_pixels(centre(with_ghost)) > 30
    assert green_pixels(centre(alone)) == 0
    assert warm_pixels(centre(with_ghost)) > 50
    # The label box is drawn bottom-left only when labels are given.
    corner = (slice(H - H // 6, H), slice(0, W // 2))
    diff = np.abs(with_ghost[corner].astype(int) - alone[corner].astype(int))
    assert diff.max() > 60


def test_png_roundtrip(backend, clip, tmp_path):
    img = render.render_reference(clip, None, width=W, height=H, return_frames=True)["images"][3]
    path = render.save_frame_png(img, tmp_path / "frame.png")
    assert path == tmp_path / "frame.png" and [p.name for p in tmp_path.iterdir()] == [path.name]
    with PIL.Image.open(path) as png:
        assert png.format == "PNG" and png.mode == "RGB"
        np.testing.assert_array_equal(np.asarray(png), img)
    with pytest.raises(ValueError, match="uint8"):
        render.save_frame_png(img.astype(np.float32), tmp_path / "bad.png")
    assert not (tmp_path / "bad.png").exists()


def test_png_keeps_grey_and_alpha(tmp_path):
    rng = np.random.default_rng(0)
    for shape, mode in (((5, 7), "L"), ((5, 7, 1), "L"), ((5, 7, 4), "RGBA")):
        img = rng.integers(0, 256, shape, dtype=np.uint8)
        want = img[..., 0] if shape[-1] == 1 else img
        path = render.save_frame_png(img, tmp_path / f"{len(shape)}{mode}.png")
        with PIL.Image.open(path) as png:
            assert png.mode == mode
            np.testing.assert_array_equal(np.asarray(png), want)


def test_failure_leaves_no_partial_file(backend, clip, tmp_path, monkeypatch):
    calls = {"n": 0}
    original = render._Offscreen.render

    def flaky(self, data, overlays=()):
        calls["n"] += 1
        if calls["n"] > 3:
            raise RuntimeError("boom")
        return original(self, data, overlays)

    monkeypatch.setattr(render._Offscreen, "render", flaky)
    with pytest.raises(RuntimeError, match="boom"):
        render.render_reference(clip, tmp_path / "x.mp4", width=W, height=H)
    assert list(tmp_path.iterdir()) == []


def test_bad_arguments_are_user_errors(clip, tmp_path):
    with pytest.raises(UserError, match="even"):
        render.render_reference(clip, tmp_path / "a.mp4", width=161, height=120)
    with pytest.raises(UserError, match="frames_qpos_ref"):
        render.render_rollout(clip.qpos, clip.qpos[:3], tmp_path / "a.mp4", 30, W, H)
    with pytest.raises(UserError, match="labels"):
        render.render_rollout(clip.qpos, None, tmp_path / "a.mp4", 30, W, H, labels=["x"])
    with pytest.raises(UserError, match="seconds"):
        render.render_reference(clip, tmp_path / "a.mp4", seconds=0)
    assert list(tmp_path.iterdir()) == []


def test_frame_selection(clip):
    idx, fps = render.reference_frame_indices(clip)
    assert fps == 30.0 and idx.tolist() == list(range(10))
    idx, _ = render.reference_frame_indices(clip, seconds=0.1)  # t = 0, 1/30, 2/30, 3/30
    assert idx.tolist() == [0, 1, 2, 3]
    idx, fps = render.reference_frame_indices(clip, fps=15.0)
    assert fps == 15.0 and idx.tolist() == [0, 2, 4, 6, 8]


def test_camera_follows_without_lag():
    fps, n = 30.0, 90
    qpos = np.zeros((n, 76))
    qpos[:, 3] = 1.0
    qpos[:, 0] = 1.5 * np.arange(n) / fps  # 1.5 m/s along +x
    qpos[:, 1] = 0.03 * np.sin(2 * np.pi * 2.0 * np.arange(n) / fps)  # step sway
    qpos[:, 2] = 0.94
    lookat, az = render.camera_path(qpos, fps)
    assert az == pytest.approx(90.0, abs=1.0)  # side view: travel is across the picture
    # Forward-backward smoothing with odd-reflection padding: no lag, even at the ends.
    assert np.max(np.abs(lookat[:, 0] - qpos[:, 0])) < 0.02
    assert np.max(np.abs(lookat[15:-15, 1])) < 0.005  # the step sway is smoothed away
    assert np.allclose(lookat[:, 2], 0.94 - render.LOOKAT_BELOW_PELVIS)
    qpos[:, [0, 1]] = qpos[:, [1, 0]]  # now walking along +y
    assert render.camera_path(qpos, fps)[1] == pytest.approx(180.0, abs=1.0)


def test_missing_backend_explains_packages():
    env = dict(os.environ, PYOPENGL_PLATFORM="bogus")
    env.pop("MUJOCO_GL", None)
    code = (
        "from polymimic.viz import render\n"
        "try:\n"
        "    render.gl_backend()\n"
        "except render.RenderError as e:\n"
        "    print('ERR', e)\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("ERR no OpenGL backend works")
    for package in ("libegl1", "libgl1-mesa-dri", "libosmesa6"):
        assert package in res.stdout
