"""The trainer skeleton shared by PPO and distillation: logs, resume, budgets, progress bar."""

import csv
from types import SimpleNamespace

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from polymimic.learn.config import DistillConfig, make_config, make_distill_config
from polymimic.learn.distill import DistillTrainer
from polymimic.learn.train import PPOTrainer
from polymimic.learn.trainer import MetricsLog, ProgressBar, Schedule


@pytest.fixture(scope="module")
def walk_expert(tmp_path_factory):
    run = tmp_path_factory.mktemp("expert") / "walk"
    PPOTrainer(make_config("tiny", clips=("walk",)), run, show_progress=False).train()
    return run / "checkpoints" / "best.pt"


def _distill_cfg(expert) -> DistillConfig:
    return make_distill_config("smoke", clips=("walk",), experts={"walk": str(expert)})


def _scalars(tb_dir) -> dict[str, list[int]]:
    """TensorBoard tag -> the steps it was written at, over every event file in tb_dir."""
    events = EventAccumulator(str(tb_dir))
    events.Reload()
    return {tag: [e.step for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def test_distillation_writes_tensorboard_events(tmp_path, walk_expert):
    run = tmp_path / "d"
    DistillTrainer(_distill_cfg(walk_expert), run, show_progress=False).train()
    steps = _scalars(run / "tb")
    for tag in ("nll", "action_mse", "lr", "student_share", "reward", "eval_gt_err"):
        assert steps[tag] == [1, 2], tag
    assert steps["eval_clip/walk_gt_err"] == [1, 2]
    header = next(csv.reader(open(run / "metrics.csv")))
    assert header == ["iteration", "samples", "wall_s", "samples_per_s", "sim_diverged", "reward",
                      "student_share", "nll", "action_mse", "lr", "eval_success",
                      "eval_gt_err"]  # fmt: skip


def test_a_wall_clock_budget_stops_distillation_shows_minutes_and_keeps_a_best(
    tmp_path, walk_expert, capsys
):
    cfg = _distill_cfg(walk_expert)
    cfg.max_minutes, cfg.max_iterations, cfg.eval_every = 1e-6, 100, 50
    summary = DistillTrainer(cfg, tmp_path / "d", show_progress=True).train()
    assert summary["stop_reason"] == "max_minutes" and summary["iteration"] == 1
    assert "/1e-06 min" in capsys.readouterr().err  # elapsed of max_minutes, not of 100 its
    # no evaluation fell inside the budget: the final policy is the best
    assert summary["best"]["iteration"] == 1
    assert (tmp_path / "d" / "checkpoints" / "best.pt").is_file()


def _write_log(path, iterations) -> None:
    log = MetricsLog(path)
    for i in iterations:
        log.write({"iteration": i, "loss": i / 10, "eval_success": ""})


def test_metrics_truncation_on_resume_keeps_rows_up_to_the_checkpoint(tmp_path):
    path = tmp_path / "metrics.csv"
    _write_log(path, range(1, 6))
    with open(path, "a") as f:
        f.write("6,0.")  # a row cut short by a kill mid-append
    log = MetricsLog(path, keep_until_iteration=3)
    log.write({"iteration": 4, "loss": 9.0, "eval_success": 1.0})
    rows = list(csv.DictReader(open(path)))
    assert [r["iteration"] for r in rows] == ["1", "2", "3", "4"]
    assert rows[3]["loss"] == "9.0" and rows[2]["loss"] == "0.3"
    MetricsLog(path, keep_until_iteration=0)  # nothing to keep: no file
    assert not path.exists()


def test_metrics_truncation_killed_midway_leaves_the_old_file_whole(tmp_path, monkeypatch):
    path = tmp_path / "metrics.csv"
    _write_log(path, range(1, 6))
    before = path.read_text()

    def killed_after_one_row(self, rows):
        self.writerow(rows[0])
        raise KeyboardInterrupt  # stands in for a kill between two writes

    monkeypatch.setattr(csv.DictWriter, "writerows", killed_after_one_row)
    with pytest.raises(KeyboardInterrupt):
        MetricsLog(path, keep_until_iteration=3)
    assert path.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.csv"]  # no temporary file left


def test_progress_bar_counts_to_the_binding_budget(capsys):
    # 32 samples per iteration: the sample budget allows 100 of the 1000 iterations
    s = Schedule(max_iterations=1000, eval_every=10, save_every=10, max_samples=3200)
    assert s.progress(10, 60.0, 6.0, 32) == (10, 100, "it")
    assert Schedule(1000, 10, 10).progress(10, 60.0, 6.0, 32) == (10, 1000, "it")
    timed = Schedule(1000, 10, 10, max_samples=3200, max_minutes=60.0)
    # at 6 s per iteration the 100 iterations end before the hour
    assert timed.progress(10, 60.0, 6.0, 32) == (10, 100, "it")
    # at 60 s per iteration the hour ends first (at iteration 60): elapsed of 60 minutes
    assert timed.progress(10, 600.0, 60.0, 32) == (10.0, 60.0, "min")
    assert timed.progress(61, 3660.0, 60.0, 32) == (60.0, 60.0, "min")  # never past the total
    assert timed.progress(0, 0.0, 0.0, 32) == (0, 100, "it")  # no rate yet

    bar = ProgressBar("run", total=100, initial=0, disable=False)
    bar.show(*timed.progress(10, 60.0, 6.0, 32), rew="0.5")
    assert "10/100" in capsys.readouterr().err
    bar.show(*timed.progress(11, 1800.0, 163.6, 32), rew="0.5")
    assert "30.00/60 min" in capsys.readouterr().err
    bar.show(*timed.progress(12, 1806.0, 6.0, 32), rew="0.5")  # faster again: iterations
    assert "12/100" in capsys.readouterr().err
    bar.close()


def test_stop_rule_order_and_success_only_on_evaluation_iterations():
    s = Schedule(max_iterations=10, eval_every=5, save_every=5, max_samples=1000,
                 max_minutes=1.0, stop_on_success=True, target_gt_err=0.05)  # fmt: skip
    solved = {"success": 1.0, "gt_err": 0.04}
    assert s.stop_reason(0, 0, 0.0, {}) is None
    assert s.stop_reason(3, 300, 10.0, solved) is None  # not an evaluation iteration
    assert s.stop_reason(5, 500, 10.0, solved) == "success"
    assert s.stop_reason(5, 500, 10.0, {"success": 1.0, "gt_err": 0.06}) is None
    assert s.stop_reason(5, 500, 10.0, {"success": 0.5, "gt_err": 0.01}) is None
    assert s.stop_reason(5, 1000, 60.0, solved) == "success"  # success is named first
    assert s.stop_reason(6, 1000, 60.0, solved) == "max_samples"
    assert s.stop_reason(6, 999, 60.0, {}) == "max_minutes"
    assert s.stop_reason(10, 999, 59.0, {}) == "max_iterations"
    unlimited = Schedule(max_iterations=10, eval_every=5, save_every=5)
    assert unlimited.stop_reason(9, 10**9, 1e9, solved) is None  # 0: no budget, no success rule
    assert unlimited.evaluates(5) and unlimited.evaluates(10) and not unlimited.evaluates(7)
    assert Schedule(12, 5, 5).evaluates(12)  # the last iteration is always evaluated


def test_the_replay_guard_ranks_new_clips_only_among_checkpoints_that_kept_the_replay():
    cfg = make_config("tiny", clips=("walk", "swing", "crawl"), unanchored_clips=("walk",))
    cfg.replay_tolerance = 0.02
    run = SimpleNamespace(cfg=cfg, replay_reference=0.75)  # the initial policy's replay success
    run.group_success = lambda ev: PPOTrainer.group_success(run, ev)

    def key(walk: float, swing: float, crawl: float) -> tuple:
        cells = {"walk": walk, "swing": swing, "crawl": crawl}
        clips = {n: {"robust_success": r, "success": r == 1.0} for n, r in cells.items()}
        return PPOTrainer.selection_key(run, {"success": 1.0, "gt_err": 0.05, "clips": clips})

    assert run.group_success(
        {
            "clips": {
                "walk": {"success": True},
                "swing": {"success": False},
                "crawl": {"success": True},
            }
        }
    ) == (1.0, 0.5)  # nominal success where no trials ran
    # the new clip learnt at the replay's expense loses to a partial one that kept the replay
    assert key(1.0, 0.5, 0.9) < key(0.5, 0.75, 0.75)
    # within the tolerance (0.74 >= 0.75 - 0.02) the new clip decides, then the replay
    assert key(0.5, 0.75, 0.75) < key(0.75, 0.75, 0.73) < key(0.75, 0.8, 0.8)
    # while none kept it, the one that kept most of it leads
    assert key(1.0, 0.5, 0.5) < key(0.0, 0.6, 0.6) < key(0.0, 0.5, 0.98)
