"""Policy rollouts and `polymimic render`: a tiny PPO checkpoint on a synthetic walk clip.

The checkpoint, its POLYMIMIC_DATA folder and the walk clip are conftest.py's fixtures.
"""

import math

import numpy as np
import pytest

from polymimic import humanoid
from polymimic.errors import UserError


def test_rollout_follows_the_evaluator_protocol(checkpoint, walk_clip):
    from polymimic.viz.rollout import load_policy, rollout_policy

    policy = load_policy(checkpoint)
    assert policy.clips == ["walk"] and policy.kind == "expert"
    r = rollout_policy(policy, "walk")
    steps = 30  # floor(1 s / (1/30 s))
    assert r["clip"] == "walk" and r["steps"] == steps and r["dt"] == pytest.approx(1 / 30)
    n = len(r["times"])
    assert n == steps  # frames 0..29; the 30th step truncates and resets the env
    assert r["sim_qpos"].shape == r["ref_qpos"].shape == (n, humanoid.NQ)
    np.testing.assert_allclose(r["times"], np.arange(n) / 30.0)
    # frame 0 is the reference start state the env spawns in
    np.testing.assert_allclose(r["sim_qpos"][0], r["ref_qpos"][0], atol=1e-5)
    assert r["gt_err"][0] < 1e-5 and np.all(np.isfinite(r["gt_err"]))
    # the reference is the clip, sampled at the control times
    clip = walk_clip()
    np.testing.assert_allclose(r["ref_qpos"][:, :3], clip.qpos[:n, :3], atol=1e-5)
    # gt_err recomputed from the recorded qpos agrees with the env's
    from polymimic.motion.clip import forward_kinematics

    model = humanoid.load_model()
    sim_pos = forward_kinematics(model, r["sim_qpos"])[0]
    ref_pos = forward_kinematics(model, r["ref_qpos"])[0]
    err = np.linalg.norm(sim_pos - ref_pos, axis=-1).mean(-1)
    np.testing.assert_allclose(err, r["gt_err"], atol=2e-4)
    # summary over steps 1..30 as the evaluator: frames hold steps 1..29, the 30th is extra
    last = r["gt_err_mean"] * steps - r["gt_err"][1:].sum()
    assert 0.0 <= last <= r["gt_err_max"] + 1e-9 and r["gt_err_max"] >= r["gt_err"].max()
    assert r["success"] == (r["gt_err_max"] <= 0.5) and r["diverged_steps"] == []

    short = rollout_policy(policy, walk_clip(), seconds=0.2)
    assert short["steps"] == 6 and len(short["times"]) == 7
    np.testing.assert_allclose(short["sim_qpos"], r["sim_qpos"][:7], atol=1e-9)  # deterministic
    with pytest.raises(UserError, match="seconds"):
        rollout_policy(policy, "walk", seconds=-1)


def test_render_command_writes_a_video_with_ghost_and_labels(checkpoint, cli, tmp_path, capsys):
    from polymimic.viz import render
    from polymimic.viz.rollout import render_policy

    try:
        render.gl_backend()
    except render.RenderError as e:
        pytest.skip(f"no OpenGL backend for headless rendering: {e}")
    out = tmp_path / "walk.mp4"
    assert cli(["render", "--checkpoint", str(checkpoint), "--clip", "walk", "--out", str(out),
                "--width", "160", "--height", "120", "--seconds", "0.3"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "wrote" in printed and "gt_err mean" in printed
    assert out.is_file() and out.stat().st_size > 1000

    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(out))
    meta = reader.__next__()
    assert tuple(meta["size"]) == (160, 120) and meta["fps"] == pytest.approx(30.0)
    frames = [np.frombuffer(f, np.uint8).reshape(120, 160, 3) for f in reader]
    assert len(frames) == 10  # frames 0..9: 0.3 s at 30 fps, plus the start frame

    info = render_policy(checkpoint, "walk", None, seconds=0.1, width=160, height=120,
                         return_frames=True, shadows=False)  # fmt: skip
    images = info["images"]
    assert info["frames"] == len(images) == 4 and info["fps"] == pytest.approx(30.0)
    img = images[-1].astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    skin = np.sum((r > 60) & (r - b > 40) & (g > b))
    ghost = np.sum((g - r > 30) & (g - b > 20))
    assert skin > 100 and ghost > 30, (skin, ghost)  # the body and its green reference ghost
    assert math.isfinite(info["gt_err_mean"]) and isinstance(info["success"], bool)


def test_render_command_errors(checkpoint, cli, tmp_path):
    assert cli(["render", "--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert cli(["render", "--checkpoint", str(checkpoint), "--clip", "nope"]) == 2
    assert not list(tmp_path.iterdir())
