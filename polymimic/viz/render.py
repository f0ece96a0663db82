"""Headless video rendering of the humanoid: kinematic references and policy rollouts.

Frames are drawn by MuJoCo's OpenGL renderer in an offscreen buffer (EGL through Mesa on a
machine without a display, or OSMesa) and piped to the ffmpeg binary bundled with
``imageio-ffmpeg`` as H.264 / yuv420p ``.mp4`` files that browsers play. Nothing is
simulated here: every frame's qpos is written to the model and only the kinematics run.

- :func:`render_rollout`: the simulated character (``qpos[:76]``) plus, optionally, the
  reference as a translucent green ghost (``qpos[76:152]`` of ``load_model(ghost=True)``),
  a title, the time and a per-frame label.
- :func:`render_reference`: a clip's kinematic reference, built on :func:`render_rollout`.
- :func:`save_frame_png`: one frame (from ``return_frames=True``) as a PNG file.
- :func:`gl_backend`: which GL backend is in use; a :class:`RenderError` (a ``UserError``)
  naming the system packages to install when none works.

The camera is a free camera on the character's right side, ``distance`` metres away and a
little above, whose look-at point follows the pelvis with zero-lag (forward-backward)
exponential smoothing, so steps do not shake the picture. Its azimuth is fixed per video:
perpendicular to the overall direction of travel, or to the initial facing for in-place
motions.
"""

from __future__ import annotations

import ctypes
import os
import sys


def _egl_libraries_load() -> bool:
    """Whether libEGL and a libOpenGL/libGL can be loaded (dlopen, no GL calls)."""
    try:
        ctypes.CDLL("libEGL.so.1")
    except OSError:
        return False
    for name in ("libOpenGL.so.0", "libGL.so.1"):
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            pass
    return False


# `import mujoco` picks its GL backend from MUJOCO_GL; ask for EGL (headless) before that
# happens, unless the user chose one. Only when EGL's libraries load: with MUJOCO_GL=egl and
# no libGL, `import mujoco` itself fails. _USER_GL remembers what the user asked for.
_USER_GL = os.environ.get("MUJOCO_GL", "").strip().lower()
if not _USER_GL and sys.platform.startswith("linux") and _egl_libraries_load():
    os.environ["MUJOCO_GL"] = "egl"

import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import PIL.Image  # noqa: E402  # Pillow: matplotlib's own image library

from polymimic import humanoid  # noqa: E402
from polymimic.errors import UserError  # noqa: E402
from polymimic.motion.clip import Clip, clip_from_qpos  # noqa: E402
from polymimic.rotations import heading_angle  # noqa: E402
from polymimic.utils import atomic_write  # noqa: E402

NQ = humanoid.NQ  # 76
DEFAULT_DISTANCE = 3.5  # m from the look-at point
DEFAULT_ELEVATION = -12.0  # degrees; negative looks down
SMOOTHING_TAU = 0.5  # s, time constant of the look-at smoothing (each direction)
LOOKAT_BELOW_PELVIS = 0.1  # m; aim a little below the pelvis: the body's middle
LOOKAT_Z_RANGE = (0.3, 1.2)  # m; keeps the horizon in view when lying down or jumping
CRF = 20  # x264 constant rate factor: lower is better quality, bigger file

_UMASK = os.umask(0o022)
os.umask(_UMASK)

_GL_INSTALL_HINT = (
    "Headless rendering needs an OpenGL backend. On Debian/Ubuntu install EGL with "
    "`apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri` (then MUJOCO_GL=egl, the "
    "default here), or OSMesa with `apt-get install -y libosmesa6` and set MUJOCO_GL=osmesa."
)


class RenderError(UserError, RuntimeError):
    """Rendering cannot run (no GL backend) or was asked for something impossible."""


# --------------------------------------------------------------------------------------------
# GL backend


_GL: tuple[str, type] | None = None  # (backend name, GLContext class), once one worked


def _forget_pyopengl() -> None:
    """Drop PyOpenGL and MuJoCo's GL modules so another platform can be tried in-process."""
    for name in list(sys.modules):
        if name == "OpenGL" or name.startswith(("OpenGL.", "mujoco.egl", "mujoco.osmesa")):
            del sys.modules[name]


def _try_backend(name: str) -> type:
    """Import MuJoCo's GLContext for ``name`` and prove it by making a context current."""
    if name == "egl":
        from mujoco.egl import GLContext
    elif name == "osmesa":
        from mujoco.osmesa import GLContext
    elif name in ("glfw", "glx", "enable", "enabled", "on", "true", "1"):
        from mujoco.glfw import GLContext
    else:
        raise RenderError(f"MUJOCO_GL={name!r} disables or names no usable GL backend")
    ctx = GLContext(16, 16)
    try:
        ctx.make_current()
    finally:
        ctx.free()
    return GLContext


def gl_backend() -> str:
    """Name of the working GL backend ('egl' or 'osmesa'); RenderError if there is none.

    With MUJOCO_GL unset, EGL is tried, then OSMesa; a backend the user named is the only
    one tried.
    """
    global _GL
    if _GL is not None:
        return _GL[0]
    candidates = ("egl", "osmesa") if not _USER_GL else (_USER_GL,)
    user_platform = os.environ.get("PYOPENGL_PLATFORM")
    errors = []
    for name in candidates:
        if user_platform is None:
            os.environ.pop("PYOPENGL_PLATFORM", None)
        try:
            cls = _try_backend(name)
        except RenderError:
            raise
        except Exception as e:  # any failure means "this backend is unusable"
            errors.append(f"{name}: {type(e).__name__}: {e}".strip())
            if user_platform is None:
                _forget_pyopengl()
            continue
        _GL = (name, cls)
        os.environ["MUJOCO_GL"] = name  # child processes and later mujoco.Renderer agree
        return name
    tried = "; ".join(errors)
    raise RenderError(f"no OpenGL backend works ({tried}). {_GL_INSTALL_HINT}")


class _Offscreen:
    """One GL context + MuJoCo render context + scene, drawing RGB frames of ``model``."""

    def __init__(
        self, model: mujoco.MjModel, width: int, height: int, shadows: bool, reflection: bool
    ):
        gl_backend()
        self.model, self.width, self.height = model, width, height
        # The offscreen buffer must hold the frame; the model asks for 1280x720 at most.
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
        self._gl = _GL[1](width, height)
        self._con = None
        try:
            self._gl.make_current()
            scale = int(np.clip(round(height / 360 * 2) * 50, 50, 300))
            self._con = mujoco.MjrContext(
                model, getattr(mujoco.mjtFontScale, f"mjFONTSCALE_{scale}")
            )
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
            if self._con.currentBuffer != mujoco.mjtFramebuffer.mjFB_OFFSCREEN:
                raise RenderError("the GL driver offers no offscreen framebuffer")
        except mujoco.FatalError as e:
            self.close()
            raise RenderError(f"MuJoCo could not set up rendering: {e}. {_GL_INSTALL_HINT}") from e
        except BaseException:
            self.close()
            raise
        self.scene = mujoco.MjvScene(model, maxgeom=1000)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(shadows)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(reflection)
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)

    def render(self, data: mujoco.MjData, overlays=()) -> np.ndarray:
        """Draw ``data``'s pose; overlays: (mjtGridPos, left text, right text) triples."""
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self.model, data, self.option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL, self.scene
        )
        mujoco.mjr_render(self._rect, self.scene, self._con)
        for gridpos, left, right in overlays:
            mujoco.mjr_overlay(
                mujoco.mjtFont.mjFONT_NORMAL, gridpos, self._rect, left, right, self._con
            )
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._con)
        return np.ascontiguousarray(self._rgb[::-1])  # OpenGL rows run bottom-up

    def close(self) -> None:
        if self._con is not None:
            self._gl.make_current()
            self._con.free()
            self._con = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------------------------
# Camera path


def _smooth(x: np.ndarray, fps: float, tau: float) -> np.ndarray:
    """Zero-lag smoothing along axis 0: exponential smoothing run forward, then backward.

    The ends are padded by odd reflection (which continues a straight-line trend), so a
    character walking at constant speed stays centred from the first frame to the last.
    """
    y = np.array(x, dtype=np.float64)
    if len(y) < 2 or tau <= 0:
        return y
    alpha = 1.0 - math.exp(-1.0 / (fps * tau))
    pad = int(math.ceil(6.0 * tau * fps))  # start-up transients decay to exp(-6)
    y = np.pad(y, [(pad, pad)] + [(0, 0)] * (y.ndim - 1), mode="reflect", reflect_type="odd")
    for t in range(1, len(y)):
        y[t] = y[t - 1] + alpha * (y[t] - y[t - 1])
    for t in range(len(y) - 2, -1, -1):
        y[t] = y[t + 1] + alpha * (y[t] - y[t + 1])
    return y[pad:-pad]


def camera_path(qpos: np.ndarray, fps: float, azimuth: float | None = None):
    """(N, 3) smoothed look-at points and the azimuth [deg] for a (N, >=7) qpos sequence."""
    root = np.asarray(qpos)[:, :3]
    lookat = _smooth(root, fps, SMOOTHING_TAU)
    lookat[:, 2] = np.clip(lookat[:, 2] - LOOKAT_BELOW_PELVIS, *LOOKAT_Z_RANGE)
    if azimuth is None:
        travel = root[-1, :2] - root[0, :2]
        if np.linalg.norm(travel) > 0.5:
            heading = math.atan2(travel[1], travel[0])
        else:
            heading = float(heading_angle(np.asarray(qpos)[0, 3:7]))
        # MuJoCo's camera looks along azimuth; +90 deg puts it on the character's right.
        azimuth = math.degrees(heading) + 90.0
    return lookat, float(azimuth)


# --------------------------------------------------------------------------------------------
# Video and PNG output


def _check_size(width: int, height: int) -> None:
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, (int, np.integer)) or not 16 <= v <= 4096 or v % 2:
            raise RenderError(
                f"video {name} must be an even number of pixels in [16, 4096], "
                f"got {v!r} (H.264/yuv420p needs even sizes)"
            )


def _write_mp4(tmp: str, frames, width: int, height: int, fps: float) -> int:
    """Encode an iterable of (H, W, 3) uint8 frames to H.264 mp4 at ``tmp``; frame count."""
    import imageio_ffmpeg

    writer = imageio_ffmpeg.write_frames(
        tmp,
        (int(width), int(height)),
        fps=float(fps),
        codec="libx264",
        pix_fmt_in="rgb24",
        pix_fmt_out="yuv420p",
        quality=None,
        macro_block_size=2,
        ffmpeg_log_level="error",
        # The temp name has no .mp4 suffix, so name the container; faststart puts the index
        # first so browsers start playing before the whole file has arrived.
        output_params=[
            "-crf",
            str(CRF),
            "-preset",
            "veryfast",
            "-movflags",
            "+faststart",
            "-f",
            "mp4",
        ],
    )
    writer.send(None)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes the file 0600; videos are for sharing
    n = 0
    try:
        for frame in frames:
            writer.send(frame)
            n += 1
    finally:
        writer.close()
    return n


def save_frame_png(image: np.ndarray, path: str | Path) -> Path:
    """Write one (H, W, 3|4) uint8 frame, e.g. ``render_rollout(...)["images"][0]``, as PNG."""
    image = np.asarray(image)
    if (
        image.dtype != np.uint8
        or image.ndim not in (2, 3)
        or (image.ndim == 3 and image.shape[2] not in (1, 3, 4))
    ):
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    picture = PIL.Image.fromarray(np.ascontiguousarray(image))  # L, RGB or RGBA from the shape

    path = Path(path)
    atomic_write(path, lambda tmp: picture.save(tmp, format="PNG"))
    return path


# --------------------------------------------------------------------------------------------
# Public rendering API


def _as_qpos(a, what: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != NQ or len(a) < 1 or (n is not None and len(a) != n):
        want = f"({n if n is not None else 'N>=1'}, {NQ})"
        raise RenderError(f"{what} must be {want} qpos frames, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise RenderError(f"{what} holds NaN or inf")
    return a


def render_rollout(
    frames_qpos_sim,
    frames_qpos_ref=None,
    out: str | Path | None = None,
    fps: float = 30.0,
    width: int = 640,
    height: int = 360,
    labels=None,
    title: str = "",
    *,
    times=None,
    distance: float = DEFAULT_DISTANCE,
    elevation: float = DEFAULT_ELEVATION,
    azimuth: float | None = None,
    shadows: bool = True,
    reflection: bool = False,
    return_frames: bool = False,
) -> dict:
    """Render a simulated qpos sequence, optionally with its reference as a ghost, to mp4.

    frames_qpos_sim: (N, 76) poses of the simulated character, one per video frame.
    frames_qpos_ref: None or (N, 76) reference poses, drawn as the translucent green ghost.
    out: the .mp4 to write (atomically: a failure leaves no file); None writes no video.
    fps: frame rate of the video (and of the time shown, unless ``times`` is given).
    labels: None or N strings drawn bottom-left on each frame, e.g. ``"gt_err 0.043 m"``.
    title: drawn top-left on every frame, beside the time.
    times: None or N seconds to print instead of ``k / fps``.
    distance, elevation, azimuth: camera; azimuth None chooses a side view (module doc).
    shadows, reflection: nicer but slower (about 2x each with software GL).
    return_frames: also return the RGB frames as ``"images"``, an (N, H, W, 3) uint8 array.

    Returns {"path", "frames", "width", "height", "fps", "seconds", "bytes", "backend",
    "render_fps"}; "seconds" is the video's length, frames / fps; "render_fps" the measured
    speed of drawing + encoding.
    """
    sim = _as_qpos(frames_qpos_sim, "frames_qpos_sim")
    n = len(sim)
    ref = None if frames_qpos_ref is None else _as_qpos(frames_qpos_ref, "frames_qpos_ref", n)
    if labels is not None:
        labels = [str(s) for s in labels]
        if len(labels) != n:
            raise RenderError(f"labels has {len(labels)} entries for {n} frames")
    if not (np.isfinite(fps) and fps > 0):
        raise RenderError(f"fps must be > 0, got {fps}")
    times = np.arange(n) / fps if times is None else np.asarray(times, dtype=np.float64)
    if times.shape != (n,):
        raise RenderError(f"times has shape {times.shape} for {n} frames")
    _check_size(width, height)
    if out is None and not return_frames:
        raise RenderError("nothing to do: give out= and/or return_frames=True")

    model = humanoid.load_model(ghost=ref is not None)
    # Lighter scene than the model's defaults, whose floor comes out nearly black.
    model.vis.headlight.ambient[:] = 0.3
    model.vis.headlight.diffuse[:] = 0.5
    data = mujoco.MjData(model)
    lookat, az = camera_path(sim, fps, azimuth)
    images = np.empty((n, height, width, 3), dtype=np.uint8) if return_frames else None
    top_left = mujoco.mjtGridPos.mjGRID_TOPLEFT
    bottom_left = mujoco.mjtGridPos.mjGRID_BOTTOMLEFT
    t0 = time.perf_counter()

    with _Offscreen(model, width, height, shadows, reflection) as r:
        r.camera.distance, r.camera.elevation, r.camera.azimuth = distance, elevation, az

        def frames():
            for k in range(n):
                data.qpos[:NQ] = sim[k]
                if ref is not None:
                    data.qpos[NQ : 2 * NQ] = ref[k]
                mujoco.mj_kinematics(model, data)
                mujoco.mj_camlight(model, data)
                r.camera.lookat[:] = lookat[k]
                overlays = [(top_left, title or " ", f"t {times[k]:6.2f} s")]
                if labels is not None and labels[k]:
                    overlays.append((bottom_left, labels[k], ""))
                img = r.render(data, overlays)
                if images is not None:
                    images[k] = img
                yield img

        path = None
        if out is None:
            for _ in frames():
                pass
        else:
            path = Path(out)
            atomic_write(path, lambda tmp: _write_mp4(tmp, frames(), width, height, fps))
    elapsed = time.perf_counter() - t0
    info = {
        "path": None if path is None else str(path),
        "frames": n,
        "width": int(width),
        "height": int(height),
        "fps": float(fps),
        "seconds": n / fps,
        "bytes": None if path is None else path.stat().st_size,
        "backend": gl_backend(),
        "render_fps": round(n / elapsed, 2) if elapsed > 0 else None,
    }
    if images is not None:
        info["images"] = images
    return info


def reference_frame_indices(clip: Clip, seconds: float | None = None, fps: float | None = None):
    """Clip frame index for each video frame: the first ``seconds`` at ``fps`` (nearest)."""
    out_fps = float(clip.fps if fps is None else fps)
    if not (np.isfinite(out_fps) and out_fps > 0):
        raise RenderError(f"fps must be > 0, got {fps}")
    duration = clip.duration
    if seconds is not None:
        if not (np.isfinite(seconds) and seconds > 0):
            raise RenderError(f"seconds must be > 0, got {seconds}")
        duration = min(duration, float(seconds))
    n = int(math.floor(duration * out_fps + 1e-6)) + 1
    idx = np.rint(np.arange(n) * clip.fps / out_fps).astype(np.int64)
    return np.clip(idx, 0, clip.num_frames - 1), out_fps


def render_reference(
    clip: Clip,
    out: str | Path | None,
    width: int = 640,
    height: int = 360,
    seconds: float | None = None,
    fps: float | None = None,
    **kwargs,
) -> dict:
    """Render a clip's kinematic reference (no physics) to an H.264 mp4.

    seconds: only the first seconds of the clip (default: all of it).
    fps: video frame rate (default: the clip's); other rates pick the nearest clip frame.
    Further keyword arguments go to :func:`render_rollout` (camera, shadows, return_frames).
    Returns render_rollout's dict.
    """
    idx, out_fps = reference_frame_indices(clip, seconds, fps)
    return render_rollout(
        clip.qpos[idx],
        None,
        out,
        fps=out_fps,
        width=width,
        height=height,
        labels=[f"frame {i}/{clip.num_frames - 1}" for i in idx],
        title=clip.name,
        **kwargs,
    )


def demo_clip(num_frames: int = 15, fps: float = 30.0, speed: float = 1.2) -> Clip:
    """A tiny synthetic walk (T-pose arms, swinging legs, moving along +x) for tests/demos."""
    t = np.arange(num_frames) / fps
    phase = 2.0 * math.pi * 1.8 * t  # ~1.8 strides per second
    qpos = np.zeros((num_frames, NQ))
    qpos[:, 0] = speed * t
    qpos[:, 2] = humanoid.TPOSE_PELVIS_HEIGHT
    qpos[:, 3] = 1.0

    def hinge(body: str, axis: str) -> int:
        return 7 + 3 * (humanoid.BODY_INDEX[body] - 1) + "xyz".index(axis)

    # A positive y rotation swings a hanging limb backwards (x forward, y left, z up).
    qpos[:, hinge("L_Hip", "y")] = -0.45 * np.sin(phase)
    qpos[:, hinge("R_Hip", "y")] = 0.45 * np.sin(phase)
    qpos[:, hinge("L_Knee", "y")] = 0.6 * np.clip(np.sin(phase + 1.2), 0, None)
    qpos[:, hinge("R_Knee", "y")] = 0.6 * np.clip(-np.sin(phase + 1.2), 0, None)
    return clip_from_qpos("demo_walk", qpos, fps, source="synthetic")


def main(argv=None) -> None:
    """``python -m polymimic.viz.render [OUT.mp4] [WIDTH HEIGHT]``: render the demo clip."""
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else Path("demo_walk.mp4")
    width, height = (int(argv[1]), int(argv[2])) if len(argv) >= 3 else (320, 240)
    info = render_reference(demo_clip(30), out, width=width, height=height, return_frames=True)
    images = info.pop("images")
    png = save_frame_png(images[len(images) // 2], out.with_suffix(".png"))
    print(f"wrote {out} and {png}: {info}")


if __name__ == "__main__":
    main()
