"""`polymimic export onnx`: one ONNX file (normaliser included) + metadata; onnxruntime check."""

import json

import numpy as np
import pytest
import torch

from polymimic import humanoid
from polymimic.errors import UserError

onnxruntime = pytest.importorskip("onnxruntime", reason="pip install onnxruntime")
pytest.importorskip("onnxscript", reason="torch's ONNX exporter needs onnxscript")


@pytest.fixture(scope="module")
def checkpoint(make_data_dir, make_checkpoint, tmp_path_factory):
    """A tiny checkpoint whose actor gives large, varied actions (a stricter comparison)."""
    root = make_data_dir(tmp_path_factory.mktemp("data"))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("POLYMIMIC_DATA", str(root))
        path = make_checkpoint(tmp_path_factory.mktemp("run") / "run")
        from polymimic.policy.checkpoint import load_checkpoint, save_checkpoint

        data = load_checkpoint(path)
        last = max(k for k in data["actor"] if k.startswith("net.") and k.endswith(".weight"))
        data["actor"][last] = data["actor"][last] * 30.0  # actions of order 0.1-1
        save_checkpoint(path, data)
        yield path


def test_export_writes_one_onnx_and_metadata(checkpoint, tmp_path):
    from polymimic.export.onnx import export_onnx
    from polymimic.viz.rollout import load_policy

    info = export_onnx(checkpoint, tmp_path / "out")
    onnx_path = tmp_path / "out" / "last.onnx"
    assert info["onnx"] == str(onnx_path) and onnx_path.is_file()
    assert sorted(p.name for p in onnx_path.parent.iterdir()) == ["last.onnx", "last.onnx.json"]
    meta = json.loads((tmp_path / "out" / "last.onnx.json").read_text())
    policy = load_policy(checkpoint)
    layout = policy.data["obs_layout"]

    assert meta["obs_dim"] == layout["obs_dim"] == 358 + 433 * 1 and meta["act_dim"] == 69
    assert meta["num_future"] == 1 and meta["obs_layout"] == layout
    parts = meta["obs_layout"]["parts"]
    assert parts[0]["start"] == 0 and parts[-1]["stop"] == meta["obs_dim"]
    assert all(a["stop"] == b["start"] for a, b in zip(parts, parts[1:], strict=False))
    assert meta["joint_names"] == list(humanoid.JOINT_NAMES) and len(meta["kp"]) == 69
    np.testing.assert_allclose(meta["kp"], humanoid.KP)
    np.testing.assert_allclose(meta["kd"], humanoid.KD)
    assert meta["control_dt"] == pytest.approx(meta["physics_timestep"] * meta["substeps"])
    assert meta["control_dt"] == pytest.approx(1 / 30) and meta["substeps"] == 2
    assert meta["armature"] == 0.15  # the run's physics, not the MJCF's 0.02
    assert meta["action"]["mode"] == "absolute" and meta["action"]["scale"] == pytest.approx(np.pi)
    assert "pd_target" in meta["action"] and meta["clips"] == ["walk"]

    # the graph alone reproduces the torch actor, normaliser included, for any batch size
    sess = onnxruntime.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["obs"]
    assert [o.name for o in sess.get_outputs()] == ["action"]
    obs = torch.randn(5, meta["obs_dim"]) * 2.0
    with torch.no_grad():
        want = policy.actor.act(obs)[0].numpy()
    got = sess.run(None, {"obs": obs.numpy()})[0]
    assert got.shape == (5, 69)
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    assert np.abs(want).max() > 0.1  # a non-trivial policy
    assert policy.actor.normalizer.count > 0  # with a trained (non-identity) normaliser


def test_check_onnx_drives_the_humanoid_within_1e5(checkpoint, tmp_path):
    from polymimic.export.onnx import check_onnx, export_onnx

    onnx_path = export_onnx(checkpoint, tmp_path)["onnx"]
    result = check_onnx(onnx_path, checkpoint, steps=100)
    assert result["steps"] == 100 and result["clip"] == "walk"  # restarts the 1 s clip
    assert result["passed"] and result["max_abs_diff"] <= 1e-5, result
    assert result["metadata_ok"] is True and np.isfinite(result["gt_err_mean"])
    assert result["diverged_steps"] == 0  # so every observation was a real one

    # a different network fails the check
    from polymimic.policy.checkpoint import load_checkpoint, save_checkpoint

    data = load_checkpoint(checkpoint)
    data["actor"]["normalizer.mean"] = data["actor"]["normalizer.mean"] + 0.5
    other = save_checkpoint(tmp_path / "other.pt", data)
    bad = check_onnx(onnx_path, other, steps=3)
    assert not bad["passed"] and bad["max_abs_diff"] > 1e-3


def test_export_command_and_errors(checkpoint, cli, tmp_path, capsys):
    out = tmp_path / "cli"
    argv = ["export", "onnx", "--checkpoint", str(checkpoint), "--out", str(out)]
    assert cli([*argv, "--check", "--steps", "5"]) == 0
    printed = capsys.readouterr().out
    assert "wrote" in printed and '"passed": true' in printed
    assert (out / "last.onnx").is_file() and (out / "last.onnx.json").is_file()

    assert cli(["export", "onnx", "--checkpoint", str(tmp_path / "none.pt")]) == 2
    from polymimic.export.onnx import check_onnx

    with pytest.raises(UserError, match="no such ONNX"):
        check_onnx(tmp_path / "none.onnx", checkpoint)
    with pytest.raises(UserError, match="steps"):
        check_onnx(out / "last.onnx", checkpoint, steps=0)
