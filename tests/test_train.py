"""Stage-1 trainer, checkpoints and the shared evaluator at tiny size."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from polymimic.cli import main
from polymimic.errors import UserError
from polymimic.learn.config import make_config
from polymimic.learn.train import PPOTrainer
from polymimic.policy.checkpoint import FORMAT, load_checkpoint

TINY = ["--preset", "tiny"]


def _iterations(run: Path) -> list[int]:
    rows = (run / "metrics.csv").read_text().strip().splitlines()[1:]
    return [int(r.split(",")[0]) for r in rows]


def test_tiny_expert_run_folder_and_checkpoint(tmp_path):
    run = tmp_path / "walk"
    assert main(["train", "expert", "--clip", "walk", *TINY, "--run", str(run)]) == 0
    for name in (
        "config.json",
        "metrics.csv",
        "summary.json",
        "checkpoints/last.pt",
        "checkpoints/best.pt",
        "eval_best.json",
    ):
        assert (run / name).is_file(), name
    assert list((run / "tb").glob("events.out.tfevents.*"))
    # weights-only loadable: no arbitrary unpickling
    raw = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert raw["format"] == FORMAT and raw["clips"] == ["walk"]
    data = load_checkpoint(run / "checkpoints" / "last.pt")
    assert data["iteration"] == 2 and data["samples"] == 2 * 8 * 4
    assert data["config"]["policy"]["actor_hidden"] == [32]
    assert "normalizer.mean" in data["actor"] and data["sim"]["substeps"] == 2
    assert _iterations(run) == [1, 2]


def test_eval_reproduces_the_saved_results(tmp_path, capsys):
    run = tmp_path / "walk"
    PPOTrainer(make_config("tiny", clips=("walk",)), run, show_progress=False).train()
    ckpt = run / "checkpoints" / "best.pt"
    assert main(["eval", "--checkpoint", str(ckpt), "--json", "--out", str(tmp_path / "e1")]) == 0
    first = json.loads((tmp_path / "e1.json").read_text())
    assert main(["eval", "--checkpoint", str(ckpt), "--out", str(tmp_path / "e2")]) == 0
    second = json.loads((tmp_path / "e2.json").read_text())
    assert first["clips"] == second["clips"]  # deterministic: mean action, clip start
    saved = json.loads((run / "eval_best.json").read_text())
    assert saved["clips"]["walk"]["gt_err"] == pytest.approx(first["clips"]["walk"]["gt_err"])
    c = first["clips"]["walk"]
    assert c["success"] == (c["gt_err_max"] <= 0.5)
    assert first["success"] == float(c["success"])
    assert (tmp_path / "e1.csv").read_text().startswith("clip,gt_err,gt_err_max,success")


def test_a_resume_may_not_change_what_an_action_means(tmp_path):
    cfg = make_config("tiny", ["max_iterations=2", "eval_every=1000"], clips=("walk",))
    PPOTrainer(cfg, tmp_path / "a", show_progress=False).train()
    other_mode = "absolute" if cfg.env.action_mode == "residual" else "residual"
    rescaled = ["env.residual_scale=0.25", "env.action_scale=1.0"]
    for changed in (rescaled, [f"env.action_mode={other_mode}"]):
        with pytest.raises(UserError, match="last.pt acts by .* other PD targets"):
            PPOTrainer(None, tmp_path / "a", resume=True, show_progress=False, overrides=changed)
    wider = ["env.action_clip=2.0", "max_iterations=3"]  # the same actions, a wider clip
    PPOTrainer(None, tmp_path / "a", resume=True, show_progress=False, overrides=wider).train()


def test_resume_after_kill_loses_nothing_beyond_last_checkpoint(tmp_path):
    run = tmp_path / "walk"
    cmd = [
        sys.executable,
        "-m",
        "polymimic.cli",
        "train",
        "expert",
        "--clip",
        "walk",
        *TINY,
        "--run",
        str(run),
        "--set",
        "max_iterations=400",
        "--set",
        "eval_every=1000",
    ]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    last = run / "checkpoints" / "last.pt"
    deadline = time.time() + 120
    while time.time() < deadline:
        if last.exists() and load_checkpoint(last)["iteration"] >= 3:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = load_checkpoint(last)["iteration"]
    assert 3 <= killed_at < 400
    resumed = PPOTrainer(
        None, run, resume=True, show_progress=False, overrides=[f"max_iterations={killed_at + 3}"]
    )
    assert resumed.iteration == killed_at
    resumed.train()
    final = load_checkpoint(last)
    assert final["iteration"] == killed_at + 3
    assert final["samples"] == (killed_at + 3) * 8 * 4
    assert _iterations(run) == list(range(1, killed_at + 4))  # no gap, no duplicate


def _run_cli(args):
    return subprocess.run(
        [sys.executable, "-m", "polymimic.cli", *args], capture_output=True, text=True
    )


def test_bad_checkpoints_and_clips_fail_cleanly(tmp_path):
    run = tmp_path / "walk"
    PPOTrainer(make_config("tiny", clips=("walk",)), run, show_progress=False).train()
    good = run / "checkpoints" / "last.pt"

    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:1000])
    r = _run_cli(["eval", "--checkpoint", str(truncated)])
    assert r.returncode == 2 and "not a readable checkpoint" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1

    other = torch.load(good, weights_only=True)
    del other["checksum"]  # edited by hand: no checksum to verify
    other["humanoid"] = "0" * 16
    torch.save(other, tmp_path / "other.pt")
    r = _run_cli(["eval", "--checkpoint", str(tmp_path / "other.pt")])
    assert r.returncode == 2 and "different humanoid" in r.stderr

    layout = torch.load(good, weights_only=True)
    del layout["checksum"]
    obs = json.loads(layout["obs_layout"])
    obs["obs_dim"] += 1
    layout["obs_layout"] = json.dumps(obs)
    torch.save(layout, tmp_path / "layout.pt")
    r = _run_cli(["eval", "--checkpoint", str(tmp_path / "layout.pt")])
    assert r.returncode == 2 and "observation layout" in r.stderr

    r = _run_cli(["train", "expert", "--clip", "moonwalk", *TINY, "--run", str(tmp_path / "x")])
    assert r.returncode == 2 and "moonwalk" in r.stderr and not (tmp_path / "x").exists()
