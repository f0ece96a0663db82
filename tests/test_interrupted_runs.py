"""Interrupted and diverging runs: a SIGKILL while a resume rewrites metrics.csv loses nothing,
the temporary files of killed writes are removed at the next start, and a learner that
diverges stops cleanly at its last good checkpoint."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from polymimic.cli import main
from polymimic.learn.config import make_config, make_distill_config
from polymimic.learn.distill import DistillTrainer
from polymimic.learn.train import PPOTrainer
from polymimic.policy.checkpoint import load_checkpoint
from polymimic.policy.loader import load_policy
from polymimic.utils import remove_stale_tmp

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}

# Runs `polymimic ARGS...` with MetricsLog's rewrite stopped halfway: the header written, then
# the marker file, then a long sleep (the test kills it there).
STALLED_REWRITE = """
import sys, time
from pathlib import Path
from polymimic.cli import main
from polymimic.learn import trainer

def stalled(path, header, rows):
    with open(path, "w", newline="") as f:
        f.write(",".join(header) + "\\n")
    Path(sys.argv[1]).write_text(str(path))
    time.sleep(600)

trainer._write_csv = stalled
sys.exit(main(sys.argv[2:]))
"""

# atomic_write(PATH) stopped inside its write: part of the content, the marker, a long sleep.
STALLED_WRITE = """
import sys, time
from pathlib import Path
from polymimic.utils import atomic_write

def write(tmp):
    Path(tmp).write_text("part of a file")
    Path(sys.argv[2]).write_text(tmp)
    time.sleep(600)

atomic_write(Path(sys.argv[1]), write)
"""


def _rows(run: Path) -> list[dict]:
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def _kill_when_marked(cmd: list[str], marker: Path, timeout_s: float = 120) -> str:
    """Start cmd, SIGKILL it once it wrote ``marker``; returns the marker's text."""
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + timeout_s
    while not marker.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate()
    assert marker.exists(), f"never reached the marked point: {err.decode()[-2000:]}"
    return marker.read_text()


def _tiny_run(run: Path, iterations: int) -> None:
    cfg = make_config("tiny", [f"max_iterations={iterations}", "eval_every=1000"], clips=("walk",))
    PPOTrainer(cfg, run, show_progress=False).train()


def test_a_kill_while_resume_rewrites_metrics_loses_nothing(tmp_path):
    run = tmp_path / "walk"
    _tiny_run(run, 3)
    with open(run / "metrics.csv", "a") as f:
        f.write("4,128,0.")  # a row cut short, as by a kill mid-append: the resume drops it
    before = _rows(run)
    assert [r["iteration"] for r in before] == ["1", "2", "3", "4"]

    marker = tmp_path / "inside_rewrite"
    argv = ["train", "expert", "--resume", "--run", str(run), "--set", "max_iterations=5"]
    tmp = Path(
        _kill_when_marked([sys.executable, "-c", STALLED_REWRITE, str(marker), *argv], marker)
    )
    # killed inside the rewrite: the new file was only half written, the old one is whole
    assert tmp.parent == run and tmp.name.startswith(".metrics.csv.") and tmp.exists()
    assert _rows(run) == before
    assert load_checkpoint(run / "checkpoints" / "last.pt")["iteration"] == 3

    # the next start removes the leftover and resumes with every row up to the checkpoint
    PPOTrainer(None, run, resume=True, show_progress=False, overrides=["max_iterations=5"]).train()
    assert not tmp.exists()
    after = _rows(run)
    assert [r["iteration"] for r in after] == ["1", "2", "3", "4", "5"]
    assert after[:3] == before[:3]  # the rows up to the checkpoint, unchanged


def test_stale_tmp_files_of_killed_writes_are_removed_at_the_next_start(tmp_path):
    run = tmp_path / "walk"
    _tiny_run(run, 1)
    stale = []
    for target in (run / "checkpoints" / "last.pt", run / "summary.json"):
        marker = tmp_path / f"{target.name}.marker"
        cmd = [sys.executable, "-c", STALLED_WRITE, str(target), str(marker)]
        stale.append(Path(_kill_when_marked(cmd, marker)))
    clips = tmp_path / "clips"
    clips.mkdir()
    marker = tmp_path / "clip.marker"
    cmd = [sys.executable, "-c", STALLED_WRITE, str(clips / "walk.npz"), str(marker)]
    stale_clip = Path(_kill_when_marked(cmd, marker))
    keep = [run / "notes.tmp", run / ".notes.tmp", clips / "mine.npz.tmp"]  # not atomic_write's
    for p in keep:
        p.write_text("mine")
    assert all(p.exists() for p in [*stale, stale_clip])
    assert load_checkpoint(run / "checkpoints" / "last.pt")["iteration"] == 1  # still whole

    PPOTrainer(None, run, resume=True, show_progress=False, overrides=["max_iterations=1"])
    assert not any(p.exists() for p in stale)
    # the clip writer's folder: `motions import --out` cleans it before importing
    assert main(["motions", "import", str(tmp_path / "missing.bvh"), "--out", str(clips)]) == 2
    assert not stale_clip.exists()
    assert all(p.exists() for p in keep)
    assert remove_stale_tmp(tmp_path / "no such folder") == []


def test_a_diverging_ppo_run_stops_at_its_last_good_checkpoint(tmp_path, capsys):
    run = tmp_path / "walk"
    # the actor learns from iteration 3 on, at a learning rate that overflows its weights
    sets = ["ppo.actor_lr=1e30", "ppo.critic_warmup_iterations=2", "max_iterations=6",
            "eval_every=1000"]  # fmt: skip
    argv = ["train", "expert", "--preset", "tiny", "--run", str(run)]
    assert main([*argv, *(a for s in sets for a in ("--set", s))]) == 2
    (err,) = [line for line in capsys.readouterr().err.splitlines() if "polymimic:" in line]
    assert "diverged in iteration 3" in err, err
    assert "checkpoints/last.pt (iteration 2) is the last good one" in err
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stop_reason"] == "diverged" and summary["iteration"] == 2
    assert "NaN or inf" in summary["diverged"]
    data = load_checkpoint(run / "checkpoints" / "last.pt")  # refuses non-finite weights
    assert data["iteration"] == 2
    policy = load_policy(run / "checkpoints" / "last.pt")
    assert torch.isfinite(policy.actor.act(torch.zeros(4, policy.actor.obs_dim))[0]).all()
    assert [r["iteration"] for r in _rows(run)] == ["1", "2"]
    assert not list(run.rglob("*.tmp"))


def test_a_diverging_distillation_saves_nothing_non_finite(tmp_path):
    from polymimic.dataset import SHIPPED_EXPERTS

    cfg = make_distill_config(
        "smoke",
        ["lr=1e30", "env.num_future=2", "env.action_mode=residual"],
        clips=("walk",),
        experts={"walk": str(SHIPPED_EXPERTS / "walk.pt")},
    )
    summary = DistillTrainer(cfg, tmp_path / "d", show_progress=False).train()
    assert summary["stop_reason"] == "diverged" and summary["checkpoint_iteration"] is None
    assert "student weights or actions" in summary["diverged"]
    assert not (tmp_path / "d" / "checkpoints").exists()  # nothing non-finite was written


def test_simulator_divergences_are_a_metrics_column(tmp_path):
    run = tmp_path / "walk"
    # every state is "diverged" at a qvel limit this low: each env resets at every step
    cfg = make_config("tiny", ["max_iterations=1", "env.sim.max_abs_qvel=1e-6"], clips=("walk",))
    PPOTrainer(cfg, run, show_progress=False).train()
    (row,) = _rows(run)
    assert int(row["sim_diverged"]) == cfg.num_envs * cfg.ppo.horizon
