"""A web viewer (viser) for clips and policy rollouts: play, pause, scrub, pick a clip.

``polymimic view [--checkpoint X] [--clip ...]`` serves a page on http://127.0.0.1:8080 (other
addresses only with ``--host``). The humanoid is drawn from the MuJoCo model itself: one mesh
per geom (capsules and boxes, meshed by trimesh), posed every frame from MuJoCo's forward
kinematics.

- Without a checkpoint the clip's kinematic reference is shown as the solid character.
- With a checkpoint, each clip's policy rollout (the evaluator's protocol, see
  :func:`polymimic.viz.rollout.rollout_policy`) is computed when the clip is first picked and
  kept; the simulated character is solid, the reference a translucent green ghost, and gt_err
  is shown live and as a chart over the whole rollout.

:func:`start_viewer` with ``block=False`` returns the running :class:`Viewer` at once (its
``server`` is the ViserServer); ``viewer.close()`` stops the playback thread and the server.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from polymimic import humanoid
from polymimic.errors import UserError
from polymimic.motion.clip import Clip

SIM_COLOR = (204, 153, 102)  # the model's rgba 0.8 0.6 0.4
GHOST_COLOR = (77, 204, 77)  # the model's ghost rgba 0.3 0.8 0.3 ...
GHOST_OPACITY = 0.35  # ... 0.35
FOLLOW_HEIGHT = 0.9  # m; the camera looks at the pelvis xy at this height
CAMERA_OFFSET = np.array([0.0, -3.5, 0.5])  # m from the look-at point: the right side (+x walk)
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
RESOLVE_TIMEOUT_S = 5.0  # a name the resolver cannot answer for this long is refused


# --------------------------------------------------------------------------------------------
# Geometry: triangle meshes of MuJoCo's primitive geoms, in the geom's own frame

# (latitude, longitude) sections of a capsule's profile and of its revolution: 6 rings per cap,
# 20 around; the inscribed polyhedron holds 97-98% of the true volume
CAPSULE_SECTIONS = (12, 20)


def geom_mesh(model: mujoco.MjModel, geom_id: int):
    """(V, 3) float32 vertices and (F, 3) uint32 outward triangles of a box, capsule or sphere
    geom, centred in the geom's frame: a capsule along z (MuJoCo's size = radius, half-length
    of the cylinder), a box of half-sizes ``size``."""
    import trimesh  # comes with viser in the optional viewer extra

    size = model.geom_size[geom_id]
    kind = mujoco.mjtGeom(int(model.geom_type[geom_id]))
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        mesh = trimesh.creation.box(extents=2.0 * size)
        mesh.unmerge_vertices()  # own vertices per face: smooth shading keeps the edges sharp
    elif kind in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE):
        half_length = float(size[1]) if kind == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.0
        mesh = trimesh.creation.capsule(2.0 * half_length, float(size[0]), CAPSULE_SECTIONS)
    else:
        raise ValueError(f"geom {geom_id} has a type the viewer does not draw ({kind})")
    return mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32)


def geom_quats(data: mujoco.MjData, geom_ids) -> np.ndarray:
    """(G, 4) wxyz world orientations of the given geoms."""
    out = np.empty((len(geom_ids), 4))
    for i, g in enumerate(geom_ids):
        mujoco.mju_mat2Quat(out[i], data.geom_xmat[g])
    return out


# --------------------------------------------------------------------------------------------
# What is played: one track per clip


@dataclass
class Track:
    """Frames to play: reference qpos, optionally a simulated rollout and its gt_err."""

    name: str
    fps: float
    times: np.ndarray  # (N,) s
    ref_qpos: np.ndarray  # (N, 76)
    sim_qpos: np.ndarray | None = None  # (N, 76), a policy rollout
    gt_err: np.ndarray | None = None  # (N,) m
    summary: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return len(self.times)

    @property
    def has_policy(self) -> bool:
        return self.sim_qpos is not None


def reference_track(clip: Clip) -> Track:
    return Track(clip.name, clip.fps, np.arange(clip.num_frames) / clip.fps, clip.qpos.copy())


def policy_track(policy, clip: Clip) -> Track:
    from polymimic.viz.rollout import rollout_policy

    r = rollout_policy(policy, clip)
    summary = {k: r[k] for k in ("gt_err_mean", "gt_err_max", "success", "steps")}
    return Track(
        clip.name, r["fps"], r["times"], r["ref_qpos"], r["sim_qpos"], r["gt_err"], summary
    )


def default_clips(policy=None) -> list:
    """The checkpoint's clips, else every clip of the dataset spec that has been imported."""
    if policy is not None:
        return policy.clips
    from polymimic.dataset import clip_file, clips_dir, load_spec

    names = [s.name for s in load_spec()[0] if clip_file(s).is_file()]
    if not names:
        raise UserError(
            f"no imported clips in {clips_dir()}: run `polymimic motions import` or pass --clip"
        )
    return names


# --------------------------------------------------------------------------------------------
# The viewer


def check_host(host: str, timeout_s: float = RESOLVE_TIMEOUT_S) -> None:
    """A one-line UserError unless ``host`` resolves (within timeout_s) to an address of this
    machine: viser waits forever for a server that cannot bind."""
    found: dict = {}

    def resolve():
        try:
            found["infos"] = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
        except (OSError, UnicodeError) as e:
            found["error"] = e

    resolver = threading.Thread(target=resolve, name="polymimic-resolve", daemon=True)
    resolver.start()
    resolver.join(timeout_s)
    if resolver.is_alive():
        raise UserError(f"--host {host}: no answer from name resolution in {timeout_s:g} s")
    if "error" in found:
        e = found["error"]
        raise UserError(f"--host {host}: cannot resolve ({getattr(e, 'strerror', None) or e})")
    problems = []
    for family, kind, proto, _, address in found["infos"]:
        with socket.socket(family, kind, proto) as probe:
            try:
                probe.bind((address[0], 0, *address[2:]))  # any free port: only the address
                return
            except OSError as e:
                problems.append(f"{address[0]}: {e.strerror}")
    raise UserError(f"--host {host}: not an address of this machine ({'; '.join(problems)})")


class Viewer:
    """A viser server showing clips and (with a policy) their rollouts. Thread-safe."""

    def __init__(
        self,
        clips,
        checkpoint=None,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        verbose: bool = False,
    ):
        import viser

        from polymimic.viz.rollout import as_clip, load_policy

        check_host(host)  # before any work
        self.policy = load_policy(checkpoint) if checkpoint is not None else None
        clips = [as_clip(c) for c in (clips or default_clips(self.policy))]
        if not clips:
            raise UserError("the viewer needs at least one clip")
        self.clips = {}
        for c in clips:
            if c.name in self.clips:
                raise UserError(f"two clips are named '{c.name}'")
            self.clips[c.name] = c
        self._tracks: dict[str, Track] = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self.playing = False
        self.frame = 0
        self.model = humanoid.load_model(ghost=True)
        self.data = mujoco.MjData(self.model)
        self.sim_geoms = [self.model.geom(n).id for n in humanoid.BODY_NAMES]
        self.ghost_geoms = [self.model.geom(f"ghost_{n}").id for n in humanoid.BODY_NAMES]

        self.server = viser.ViserServer(host=host, port=port, label="polymimic", verbose=verbose)
        try:
            self._build_scene()
            self._build_gui()
            self.select(next(iter(self.clips)))
        except BaseException:
            self.server.stop()
            raise
        self._thread = threading.Thread(target=self._playback, name="polymimic-view", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ construction
    def _build_scene(self) -> None:
        scene = self.server.scene
        scene.set_up_direction("+z")
        floor = dict(cell_size=0.5, section_size=2.0, plane_color=(225, 228, 232))
        scene.add_grid("/floor", 40.0, 40.0, plane_opacity=1.0, shadow_opacity=0.2, **floor)
        sun = dict(color=(255, 255, 255), intensity=1.5, cast_shadow=True)
        scene.add_light_directional("/sun", wxyz=(0.92, 0.2, 0.33, 0.0), **sun)
        self.root = {"sim": scene.add_frame("/sim", show_axes=False)}
        self.root["ghost"] = scene.add_frame("/ghost", show_axes=False)
        self.handles: dict[str, object] = {}
        for which, ids in (("sim", self.sim_geoms), ("ghost", self.ghost_geoms)):
            ghost = which == "ghost"
            for body, gid in zip(humanoid.BODY_NAMES, ids, strict=True):
                verts, faces = geom_mesh(self.model, gid)
                name = f"/{which}/{body}"
                self.handles[name] = scene.add_mesh_simple(
                    name,
                    verts,
                    faces,
                    color=GHOST_COLOR if ghost else SIM_COLOR,
                    opacity=GHOST_OPACITY if ghost else None,
                    cast_shadow=not ghost,
                    receive_shadow=not ghost,
                )

    def _build_gui(self) -> None:
        gui = self.server.gui
        what = "policy rollout + reference ghost" if self.policy else "kinematic reference"
        src = f"`{self.policy.path}`" if self.policy else "no checkpoint"
        gui.add_markdown(f"**polymimic viewer**: {what} ({src})")
        self.gui_clip = gui.add_dropdown("Clip", tuple(self.clips))
        self.gui_play = gui.add_button("Play")
        self.gui_frame = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
        self.gui_speed = gui.add_slider("Speed", min=0.1, max=2.0, step=0.1, initial_value=1.0)
        self.gui_loop = gui.add_checkbox("Loop", True)
        self.gui_follow = gui.add_checkbox("Follow camera", True)
        self.gui_show_sim = gui.add_checkbox("Simulated", True, disabled=self.policy is None)
        self.gui_show_ghost = gui.add_checkbox("Reference ghost", self.policy is not None,
                                               disabled=self.policy is None)  # fmt: skip
        self.gui_time = gui.add_text("Time [s]", "0.00", disabled=True)
        self.gui_err = gui.add_text("gt_err [m]", "-", disabled=True)
        self.gui_summary = gui.add_markdown("")
        self.gui_chart = None
        if self.policy is not None:
            self.gui_chart = gui.add_uplot(
                (np.zeros(2), np.zeros(2)),
                ({"label": "t [s]"}, {"label": "gt_err [m]", "stroke": "#d9480f", "width": 2}),
                title="gt_err over the rollout",
                scales={"x": {"time": False}},  # seconds, not dates
                aspect=1.6,
            )

        self.gui_clip.on_update(lambda _: self.select(self.gui_clip.value))
        self.gui_play.on_click(lambda _: self.pause() if self.playing else self.play())
        self.gui_frame.on_update(lambda _: self._draw(int(self.gui_frame.value)))
        self.gui_show_sim.on_update(lambda _: self._apply_visibility())
        self.gui_show_ghost.on_update(lambda _: self._apply_visibility())
        self.server.on_client_connect(lambda client: self._place_camera(client))

    # ------------------------------------------------------------------ state
    @property
    def track(self) -> Track:
        """The track of the clip the dropdown shows."""
        return self.get_track(self.gui_clip.value)

    def get_track(self, name: str) -> Track:
        """The track of clip ``name`` (its rollout is computed on first use and kept)."""
        with self._lock:
            if name not in self._tracks:
                clip = self.clips[name]
                self._tracks[name] = (
                    policy_track(self.policy, clip) if self.policy else reference_track(clip)
                )
            return self._tracks[name]

    def select(self, name: str) -> None:
        """Show clip ``name`` from its first frame (the dropdown calls this)."""
        if name not in self.clips:
            raise UserError(f"clip '{name}' is not in this viewer ({', '.join(self.clips)})")
        with self._lock:
            if self.gui_clip.value != name:
                self.gui_clip.value = name  # its callback calls select(name) again
                return
            tr = self.get_track(name)
            self.gui_frame.value = 0
            self.gui_frame.max = max(tr.num_frames - 1, 1)
            self._t0, self._frame0 = time.perf_counter(), 0
            if tr.has_policy:
                s = tr.summary
                ok = "yes" if s["success"] else "**no**"
                self.gui_summary.content = (
                    f"rollout: {s['steps']} steps, gt_err mean {s['gt_err_mean']:.3f} m, "
                    f"max {s['gt_err_max']:.3f} m, success {ok}"
                )
                err = np.where(np.isfinite(tr.gt_err), tr.gt_err, np.nan)
                self.gui_chart.data = (tr.times.astype(np.float64), err.astype(np.float64))
            else:
                self.gui_summary.content = (
                    f"{tr.num_frames} frames at {tr.fps:g} fps ({tr.times[-1]:.2f} s)"
                )
            self._apply_visibility()
            self.show_frame(0)
            position, target = self._camera_pose()
            self.server.initial_camera.position = position  # new clients, and "Reset View"
            self.server.initial_camera.look_at = target
            for client in self.server.get_clients().values():
                self._place_camera(client)

    def _apply_visibility(self) -> None:
        policy = self.track.has_policy
        self.root["sim"].visible = bool(self.gui_show_sim.value) or not policy
        self.root["ghost"].visible = policy and bool(self.gui_show_ghost.value)

    def show_frame(self, k: int) -> None:
        """Go to frame k of the current track (moves the slider, poses the characters)."""
        with self._lock:
            k = int(np.clip(k, 0, self.track.num_frames - 1))
            if int(self.gui_frame.value) != k:
                self.gui_frame.value = k  # its callback draws the frame
            else:
                self._draw(k)

    def _draw(self, k: int) -> None:
        """Pose the characters at frame k of the current track."""
        with self._lock:
            tr = self.track
            k = int(np.clip(k, 0, tr.num_frames - 1))
            self.frame = k
            ref = tr.ref_qpos[k]
            sim = tr.sim_qpos[k] if tr.has_policy else ref
            self.data.qpos[: humanoid.NQ] = sim
            self.data.qpos[humanoid.NQ :] = ref
            mujoco.mj_kinematics(self.model, self.data)
            with self.server.atomic():
                for which, ids in (("sim", self.sim_geoms), ("ghost", self.ghost_geoms)):
                    quats = geom_quats(self.data, ids)
                    for body, gid, q in zip(humanoid.BODY_NAMES, ids, quats, strict=True):
                        h = self.handles[f"/{which}/{body}"]
                        h.position = self.data.geom_xpos[gid].copy()
                        h.wxyz = q
                self.gui_time.value = f"{tr.times[k]:.2f}"
                if tr.has_policy:
                    e = tr.gt_err[k]
                    self.gui_err.value = f"{e:.4f}" if np.isfinite(e) else "diverged"
                if self.gui_follow.value:
                    for client in self.server.get_clients().values():
                        self._follow(client, sim)

    def pelvis_target(self, qpos) -> np.ndarray:
        return np.array([qpos[0], qpos[1], FOLLOW_HEIGHT])

    def _follow(self, client, qpos) -> None:
        cam = client.camera
        target = self.pelvis_target(qpos)
        offset = np.asarray(cam.position) - np.asarray(cam.look_at)
        if not np.all(np.isfinite(offset)) or np.linalg.norm(offset) < 1e-3:
            offset = CAMERA_OFFSET
        with client.atomic():  # position first: viser's position setter moves look_at along
            cam.position = target + offset
            cam.look_at = target

    def _place_camera(self, client) -> None:
        """Look at the character from its right side, a little above (as the videos do)."""
        position, target = self._camera_pose()
        with client.atomic():
            client.camera.position = position
            client.camera.look_at = target

    def _camera_pose(self):
        """(position, look_at) of the default view of the current frame."""
        tr = self.track
        q = tr.sim_qpos[self.frame] if tr.has_policy else tr.ref_qpos[self.frame]
        target = self.pelvis_target(q)
        return target + CAMERA_OFFSET, target

    # ------------------------------------------------------------------ playback
    def play(self) -> None:
        with self._lock:
            if self.frame >= self.track.num_frames - 1:
                self.gui_frame.value = 0
            self._t0, self._frame0 = time.perf_counter(), self.frame
            self.playing = True
            self.gui_play.label = "Pause"

    def pause(self) -> None:
        with self._lock:
            self.playing = False
            self.gui_play.label = "Play"

    def _playback(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                tr = self._tracks.get(self.gui_clip.value)
                if self.playing and tr is not None:
                    elapsed = (time.perf_counter() - self._t0) * float(self.gui_speed.value)
                    k = self._frame0 + int(elapsed * tr.fps)
                    if k >= tr.num_frames:
                        if self.gui_loop.value:
                            self._t0, self._frame0 = time.perf_counter(), 0
                            k = 0
                        else:
                            k = tr.num_frames - 1
                            self.pause()
                    if k != self.frame:
                        self.show_frame(k)
                fps = tr.fps if tr is not None else 30.0
            self._stop.wait(0.5 / fps)

    # ------------------------------------------------------------------ lifetime
    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}"

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.server.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def start_viewer(
    checkpoint=None,
    clips=None,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    block: bool = True,
    play: bool = False,
    verbose: bool = True,
) -> Viewer:
    """Serve the viewer. ``block=False`` returns the running Viewer (``.server``, ``.close()``).

    clips: names, clip file paths or Clip objects (default: the checkpoint's clips, else every
    imported clip). host: 127.0.0.1 serves this machine only; give another address (0.0.0.0)
    to serve others. ``block=True`` serves until Ctrl-C, then closes.
    """
    viewer = Viewer(clips, checkpoint, host=host, port=port, verbose=verbose)
    if play:
        viewer.play()
    if not block:
        return viewer
    print(f"polymimic viewer on {viewer.url} (Ctrl-C to stop)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    return viewer
