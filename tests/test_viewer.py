"""The viser web viewer: meshes from the MuJoCo model, playback state, a headless browser."""

import base64
import json
import math
import os
import shutil
import signal
import subprocess
import time
import urllib.request

import mujoco
import numpy as np
import pytest

from polymimic import humanoid
from polymimic.viz import viewer as V

pytest.importorskip("viser", reason="the viewer needs viser: pip install polymimic[viewer]")

BODIES = humanoid.BODY_NAMES


def signed_volume(verts, faces):
    a, b, c = (verts[faces[:, i]].astype(np.float64) for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def assert_closed_and_oriented(verts, faces):
    """Every edge (vertices matched by position) is used once in each direction."""
    _, same = np.unique(np.round(verts, 6), axis=0, return_inverse=True)
    f = same.reshape(-1)[faces]
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)
    assert {tuple(e) for e in directed} == {tuple(e) for e in directed[:, ::-1]}


def test_geom_meshes_fill_their_geoms(model):
    kinds = {int(model.geom_type[model.geom(n).id]) for n in BODIES}
    assert kinds == {int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CAPSULE)}
    for name in BODIES:
        gid = model.geom(name).id
        verts, faces = V.geom_mesh(model, gid)
        assert verts.dtype == np.float32 and faces.dtype == np.uint32 and faces.shape[1] == 3
        assert_closed_and_oriented(verts, faces)
        size = model.geom_size[gid].astype(np.float64)
        if model.geom_type[gid] == mujoco.mjtGeom.mjGEOM_BOX:  # half-sizes along the geom axes
            np.testing.assert_allclose(verts.max(0), size, rtol=1e-6)
            np.testing.assert_allclose(verts.min(0), -size, rtol=1e-6)
            assert signed_volume(verts, faces) == pytest.approx(8 * np.prod(size), rel=1e-5)
        else:  # capsule along z: radius, half-length of the cylinder
            r, h = size[0], size[1]
            np.testing.assert_allclose(verts.max(0), [r, r, h + r], rtol=1e-6)
            np.testing.assert_allclose(verts.min(0), [-r, -r, -h - r], rtol=1e-6)
            assert np.linalg.norm(verts[:, :2], axis=1).max() == pytest.approx(r, rel=1e-6)
            exact = math.pi * r * r * 2 * h + 4 / 3 * math.pi * r**3
            assert 0.96 * exact < signed_volume(verts, faces) < exact  # inscribed: a bit less


def test_sphere_mesh_and_undrawn_geoms():
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="sphere" size="0.1"/>'
        '<geom type="cylinder" size="0.1 0.2"/></worldbody></mujoco>'
    )
    verts, faces = V.geom_mesh(m, 0)
    assert_closed_and_oriented(verts, faces)
    np.testing.assert_allclose(np.linalg.norm(verts, axis=1), 0.1, rtol=1e-6)
    assert 0.96 * 4 / 3 * math.pi * 0.1**3 < signed_volume(verts, faces) < 4 / 3 * math.pi * 0.1**3
    with pytest.raises(ValueError, match="does not draw"):
        V.geom_mesh(m, 1)


def wait_until(cond, timeout=5.0):
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        if cond():
            return True
        time.sleep(0.02)
    return False


@pytest.fixture
def ref_viewer(walk_clip):
    slow = walk_clip(61)
    slow.name = "walk_long"
    v = V.start_viewer(clips=[walk_clip(), slow], port=0, block=False, verbose=False)
    yield v
    v.close()


def test_reference_viewer_scene_and_playback(ref_viewer):
    v = ref_viewer
    assert v.server.get_host() == "127.0.0.1" and v.port > 0
    assert v.url == f"http://127.0.0.1:{v.port}"
    # the humanoid is in viser's scene: one mesh per geom, for the body and for the ghost
    assert len(v.handles) == 2 * len(BODIES)
    for which in ("sim", "ghost"):
        for body in BODIES:
            name = f"/{which}/{body}"
            assert v.server.scene.get_handle_by_name(name) is v.handles[name]
    assert v.root["sim"].visible and not v.root["ghost"].visible  # no policy: no ghost
    assert v.gui_clip.options == ("walk", "walk_long") and v.gui_frame.max == 30

    # a frame poses every geom where MuJoCo's kinematics put it
    v.show_frame(12)
    assert v.frame == 12 and v.gui_frame.value == 12 and v.gui_time.value == "0.40"
    data = mujoco.MjData(v.model)
    data.qpos[: humanoid.NQ] = v.track.ref_qpos[12]
    mujoco.mj_kinematics(v.model, data)
    for body in BODIES:
        gid = v.model.geom(body).id
        h = v.handles[f"/sim/{body}"]
        np.testing.assert_allclose(h.position, data.geom_xpos[gid], atol=1e-6)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, np.asarray(h.wxyz, dtype=np.float64))
        np.testing.assert_allclose(mat, data.geom_xmat[gid], atol=1e-6)

    # scrubbing = moving the slider
    v.gui_frame.value = 3
    assert v.frame == 3
    # the dropdown picks a clip and rewinds
    v.gui_clip.value = "walk_long"
    assert v.track.name == "walk_long" and v.gui_frame.max == 60 and v.frame == 0
    # play advances in real time, pause stops
    v.play()
    assert v.gui_play.label == "Pause"
    assert wait_until(lambda: v.frame >= 5)
    v.pause()
    stopped = v.frame
    time.sleep(0.2)
    assert v.frame == stopped and v.gui_play.label == "Play"
    with pytest.raises(Exception, match="not in this viewer"):
        v.select("nope")


@pytest.fixture(scope="module")
def policy_viewer(checkpoint):
    v = V.start_viewer(checkpoint=checkpoint, port=0, block=False, verbose=False)
    yield v
    v.close()


def test_policy_viewer_shows_rollout_ghost_and_gt_err(policy_viewer):
    v = policy_viewer
    tr = v.track
    assert tr.name == "walk" and tr.has_policy and tr.num_frames == 30  # the checkpoint's clip
    assert v.root["sim"].visible and v.root["ghost"].visible
    t, err = v.gui_chart.data
    np.testing.assert_allclose(t, tr.times)
    np.testing.assert_allclose(err, tr.gt_err)
    assert "gt_err mean" in v.gui_summary.content
    v.show_frame(20)
    assert float(v.gui_err.value) == pytest.approx(tr.gt_err[20], abs=1e-4)
    # the ghost shows the reference, the body the simulation
    pelvis = v.model.geom("ghost_Pelvis").id
    data = mujoco.MjData(v.model)
    data.qpos[humanoid.NQ :] = tr.ref_qpos[20]
    mujoco.mj_kinematics(v.model, data)
    np.testing.assert_allclose(v.handles["/ghost/Pelvis"].position, data.geom_xpos[pelvis],
                               atol=1e-6)  # fmt: skip
    v.gui_show_ghost.value = False
    assert not v.root["ghost"].visible
    v.gui_show_ghost.value = True
    v.show_frame(0)


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class HeadlessChromium:
    """Debian's Chromium, headless with software WebGL, driven over the DevTools protocol."""

    def __init__(self, profile, width=1200, height=800):
        from websockets.sync.client import connect

        self.proc = subprocess.Popen(
            [
                _chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", f"--user-data-dir={profile}",
                "--enable-unsafe-swiftshader", "--use-angle=swiftshader",  # software WebGL
                f"--window-size={width},{height}", "--hide-scrollbars",
                "--remote-debugging-port=0", "--remote-debugging-address=127.0.0.1",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
            env={**os.environ, "HOME": str(profile)},
        )  # fmt: skip
        try:
            port_file = profile / "DevToolsActivePort"
            if not wait_until(lambda: port_file.is_file() and port_file.read_text().strip(), 30):
                raise RuntimeError("chromium did not start its DevTools server")
            port = int(port_file.read_text().split()[0])
            pages = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list"))
            page = next(p for p in pages if p["type"] == "page")
            self.ws = connect(page["webSocketDebuggerUrl"], max_size=2**27, open_timeout=30)
        except BaseException:
            self.close()
            raise
        self._id = 0
        self.cmd("Emulation.setDeviceMetricsOverride", width=width, height=height,
                 deviceScaleFactor=1, mobile=False)  # fmt: skip

    def cmd(self, method, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=60))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    def screenshot(self, path):
        data = self.cmd("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self):
        ws = getattr(self, "ws", None)
        if ws is not None:
            try:
                self.cmd("Browser.close")
            except Exception:
                pass
            ws.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)  # our own process group only
            self.proc.wait(timeout=10)


def humanoid_pixels(path):
    """(skin, ghost) pixel counts of a screenshot: the body's colour and the green ghost's."""
    import matplotlib.image as mpimg

    img = (mpimg.imread(str(path))[..., :3] * 255).astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    skin = int(np.sum((r > 60) & (r - b > 40) & (g > b) & (r - g > 15)))
    ghost = int(np.sum((g - r > 25) & (g - b > 15)))
    return img, skin, ghost


@pytest.mark.skipif(
    _chromium() is None,
    reason="headless browser test needs Chromium: apt-get install -y chromium "
    "(Debian; Ubuntu: chromium-browser)",
)
def test_page_loads_in_headless_chromium(policy_viewer, tmp_path):
    pytest.importorskip("websockets.sync.client", reason="needs websockets >= 13")
    v = policy_viewer
    v.show_frame(15)
    connected = []
    v.server.on_client_connect(lambda client: connected.append(client.client_id))
    profile = tmp_path / "profile"
    profile.mkdir()
    browser = HeadlessChromium(profile, 1200, 800)
    try:
        browser.cmd("Page.enable")
        browser.cmd("Page.navigate", url=v.url)
        assert wait_until(lambda: connected, 60), "the page never opened the viewer's websocket"
        title = browser.cmd("Runtime.evaluate", expression="document.title")["result"]["value"]
        canvases = browser.cmd(
            "Runtime.evaluate", expression="document.querySelectorAll('canvas').length"
        )["result"]["value"]
        assert canvases >= 1, f"no WebGL canvas on the page (title {title!r})"
        shot = tmp_path / "viewer.png"
        t0 = time.perf_counter()
        counts = []
        while True:  # software WebGL; the scene fades in: wait for two alike screenshots
            img, skin, ghost = humanoid_pixels(browser.screenshot(shot))
            counts.append((skin, ghost))
            settled = len(counts) > 1 and abs(counts[-2][0] - skin) <= 0.03 * skin
            if (settled and skin > 1000 and ghost > 300) or time.perf_counter() - t0 > 45:
                break
            time.sleep(0.5)
    finally:
        browser.close()
    assert img.shape[:2] == (800, 1200)
    assert float(img.std()) > 10  # not blank
    assert skin > 1000, f"humanoid not visible in the screenshot ({counts} skin, ghost pixels)"
    assert ghost > 300, f"reference ghost not visible in the screenshot ({counts})"
    keep = os.environ.get("POLYMIMIC_KEEP_SCREENSHOT")
    if keep:
        shutil.copy(shot, keep)
