"""`polymimic track`: import, check, verdict, --adapt, bad input; the trackability limits."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from polymimic import humanoid
from polymimic.cli import main
from polymimic.dataset import SHIPPED_DATA
from polymimic.eval.core import PerturbedEvalConfig
from polymimic.eval.evaluate import evaluate_policy
from polymimic.motion.clip import clip_from_qpos, forward_kinematics
from polymimic.policy.loader import load_policy
from polymimic.track import (
    ADAPT_NEW_CLIP_SHARE,
    ADAPT_REPLAY_TOLERANCE,
    LIMITS,
    longest_run,
    trackability,
    untrackable_reasons,
)

STAND = SHIPPED_DATA / "raw" / "accad_female1" / "Female1_A01_Stand.bvh"
REPO = Path(__file__).resolve().parents[1]


def _bvh_slice(path: Path, frames: int) -> Path:
    """The first ``frames`` frames of the shipped standing take, as a BVH file."""
    head, motion = STAND.read_text().split("MOTION\n", 1)
    lines = motion.splitlines()
    rows = [ln for ln in lines[2:] if ln.strip()][:frames]
    path.write_text(head + "MOTION\n" + f"Frames:\t{frames}\n" + lines[1] + "\n" + "\n".join(rows))
    return path


@pytest.fixture(scope="module")
def stand(tmp_path_factory):
    """A 1.5 s slice of the shipped A01_Stand take (30 fps)."""
    return _bvh_slice(tmp_path_factory.mktemp("motion") / "stand.bvh", 46)


def _figures(qpos, fps=30.0, place_on_floor=True):
    clip = clip_from_qpos("c", qpos, fps, place_on_floor=place_on_floor)
    *_, lowest = forward_kinematics(humanoid.load_model(), clip.qpos)
    return trackability(clip, lowest)


def test_longest_run():
    assert longest_run(np.array([0, 1, 1, 0, 1, 1, 1, 0], bool)) == (3, 4)
    assert longest_run(np.array([1, 1, 0], bool)) == (2, 0)
    assert longest_run(np.zeros(4, bool)) == (0, 0)


def test_untrackable_reasons_name_what_the_humanoid_cannot_do(synthetic_qpos):
    def calm(frames):  # turning and walking on, the pelvis at one height, limbs nearly still
        qpos = synthetic_qpos(frames)
        qpos[:, 2] = 1.0
        qpos[:, 7:] *= 0.1
        return qpos

    assert untrackable_reasons(_figures(calm(60))) == []

    short = _figures(calm(20))  # 0.63 s
    assert [r.split(" (")[0] for r in untrackable_reasons(short)] == ["it is too short"]

    flying = calm(90)
    flying[20:70, 2] += 0.5  # 1.67 s half a metre up
    (reason,) = untrackable_reasons(_figures(flying))
    assert reason.startswith("it leaves the floor for 1.67 s from 0.67 s")

    sunk = calm(60)
    sunk[:, 2] -= 1.2  # most of the body under the floor, as placed
    assert any("penetrates the floor" in r for r in untrackable_reasons(_figures(sunk, 30, False)))

    fast = calm(60)
    fast[:, 7 + 3] = 1.0 * np.arange(60)  # L_Knee_x at 30 rad/s
    (reason,) = untrackable_reasons(_figures(fast))
    assert "faster than the humanoid's limits (hinge L_Knee_x at 30.0 rad/s" in reason
    assert f"limit {LIMITS.max_hinge_speed_rad_s:g} rad/s" in reason


def test_track_gives_the_evaluators_figures_and_a_verdict(data_dir, checkpoint, stand, tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    argv = [sys.executable, "-m", "polymimic.cli", "track", str(stand), "--checkpoint"]
    argv += [str(checkpoint), "--trials", "2", "--no-video", "--out", str(out)]
    done = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    (row,) = json.loads((out / "track.json").read_text())["clips"]
    assert row["name"] == "stand" and row["check"]["ok"] and row["reasons"] == []
    assert row["verdict"] in ("tracked", "lost") and row["line"] in done.stdout.splitlines()
    # the numbers are the shared evaluator's, on the clip file track imported
    clip_file = out / "clips" / "stand.npz"
    assert row["clip_file"] == str(clip_file.resolve())
    policy = load_policy(checkpoint, backend="cpu")
    want = evaluate_policy(policy, [str(clip_file)], PerturbedEvalConfig(trials=2))
    want = want["clips"][str(clip_file)]
    for key in ("gt_err", "gt_err_max", "success", "robust_success", "robust_gt_err"):
        assert row["eval"][key] == pytest.approx(want[key], abs=1e-12), key


def test_track_adapt_reports_before_and_after_on_new_and_replayed_clips(
    data_dir, checkpoint, stand, tmp_path, capsys
):
    out = tmp_path / "out"
    argv = ["track", str(stand), "--checkpoint", str(checkpoint), "--trials", "1"]
    argv += ["--no-video", "--out", str(out), "--adapt", "0.05", "--preset", "smoke"]
    assert main(argv) == 0
    stdout = capsys.readouterr().out
    report = json.loads((out / "track.json").read_text())["adapt"]
    adapted = load_policy(report["checkpoint"])
    assert adapted.clips == [str((out / "clips" / "stand.npz").resolve()), "walk"]
    assert adapted.kind == "finetune" and adapted.trained_env_config.perturb.yaw_deg == 180
    assert set(report["before"]) == set(report["after"]) == {"stand", "walk"}
    assert set(report["groups"]) == {"new clips (1)", "replay clips (1)"}
    # the run samples the new clip at ADAPT_NEW_CLIP_SHARE (an empty list would be equal shares)
    config = json.loads((out / "adapt" / "config.json").read_text())
    assert config["clip_weights"] == pytest.approx([ADAPT_NEW_CLIP_SHARE, 1 - ADAPT_NEW_CLIP_SHARE])
    # and the KL anchor holds the replay's states only
    assert config["unanchored_clips"] == [adapted.clips[0]]
    # and its best keeps the replay within the tolerance of the policy's own start on it
    assert config["replay_tolerance"] == ADAPT_REPLAY_TOLERANCE
    assert 0.0 <= report["summary"]["replay_reference"] <= 1.0
    with open(out / "adapt" / "metrics.csv") as f:
        assert {"eval_new_success", "eval_replay_success"} <= set(next(csv.reader(f)))
    assert report["summary"]["stop_reason"] == "max_iterations"  # the smoke preset: 2
    assert "after adapting: stand: " in stdout and "replay clips (1)" in stdout
    # a second adaptation into the same folder is refused before any work, as are bad settings
    assert main(argv) == 2
    assert "holds an earlier adaptation" in capsys.readouterr().err
    assert main([*argv[:-4], "--out", str(tmp_path / "b"), "--adapt", "1", "--set", "ppo.x=1"]) == 2
    assert "unknown field 'x'" in capsys.readouterr().err
    assert main([*argv[:-4], "--set", "ppo.actor_lr=1e-5"]) == 2  # --set without --adapt
    assert "settings of --adapt" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


def test_corrupt_file_one_line_exit_2_and_keep_going(data_dir, checkpoint, stand, tmp_path, capsys):
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0\n")
    short = _bvh_slice(tmp_path / "short.bvh", 20)
    base = ["--checkpoint", str(checkpoint), "--trials", "1", "--no-video"]
    assert main(["track", str(bad), str(stand), *base, "--out", str(tmp_path / "a")]) == 2
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and "bad.bvh" in captured.err
    assert "stand" not in captured.out  # nothing ran

    argv = ["track", str(bad), str(short), str(stand), *base, "--keep-going"]
    assert main([*argv, "--out", str(tmp_path / "b")]) == 2
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert any(ln.startswith("stand: tracked") or ln.startswith("stand: lost") for ln in lines)
    assert "short: not trackable because it is too short (0.63 s < 1 s)" in lines
    assert captured.err.splitlines()[-1].startswith("polymimic: error: 1 file(s) failed: ")
    assert str(bad) in captured.err.splitlines()[-1]
