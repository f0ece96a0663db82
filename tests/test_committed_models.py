"""The committed experts, Table 1 and the demo reproduce their committed evaluation results."""

import csv
import json
from pathlib import Path

import pytest
import tomllib

from polymimic.dataset import SHIPPED_EXPERTS, demo_policy
from polymimic.eval.core import PerturbedEvalConfig
from polymimic.eval.evaluate import evaluate_checkpoint

MODELS = SHIPPED_EXPERTS
EXPERTS = sorted(p for p in MODELS.glob("*.pt") if (MODELS / p.stem / "eval.json").is_file())
UNIFIED = SHIPPED_EXPERTS.parent / "unified"
# the released unified policies with their own evaluations (scripts/release_unified.sh)
RELEASED_UNIFIED = sorted(
    p for p in UNIFIED.glob("*.pt") if (UNIFIED / p.stem / "eval.json").is_file()
)
RELEASED = EXPERTS + RELEASED_UNIFIED
INDEX = tomllib.loads((UNIFIED.parent / "released.toml").read_text())
TRACK = INDEX["track"]  # the ACCAD-31 policy `polymimic track` runs (issue 14)
# the six-clip policies of Table 1, which issue 13's goals hold for
TABLE1_UNIFIED = [p for p in RELEASED_UNIFIED if p.stem != TRACK["model"]]


@pytest.mark.parametrize("path", RELEASED, ids=[p.stem for p in RELEASED])
def test_committed_model_reproduces_its_results(path, assert_reproduces):
    """Nominal and, where recorded, the perturbed trials of the same seed."""
    saved = json.loads((path.parent / path.stem / "eval.json").read_text())
    perturbed = None
    if "perturbed_eval" in saved:
        p = saved["perturbed_eval"]
        perturbed = PerturbedEvalConfig(trials=p["trials"], seed=p["seed"], pushes=p["pushes"])
    assert_reproduces(evaluate_checkpoint(path, perturbed=perturbed), saved)


def test_experts_meet_the_goals():
    """Each expert: nominal success with gt_err <= 0.06 m (walk, the paper's example) and
    robust success >= 0.98 over 32 trials of a seed its training never evaluated."""
    for path in EXPERTS:
        saved = json.loads((MODELS / path.stem / "eval.json").read_text())
        assert saved["success"] == 1.0, path.stem
        robust = MODELS / path.stem / "eval_robust.json"
        if robust.is_file():
            r = json.loads(robust.read_text())
            assert r["perturbed_eval"]["trials"] >= 32 and r["perturbed_eval"]["seed"] != 0
            assert r["robust_success"] >= 0.98, (path.stem, r["robust_success"])
    saved = json.loads((MODELS / "walk" / "eval.json").read_text())
    assert saved["clips"]["walk"]["gt_err"] <= 0.06


@pytest.mark.parametrize("path", TABLE1_UNIFIED, ids=[p.stem for p in TABLE1_UNIFIED])
def test_released_unified_policy_meets_the_goals(path):
    """Issue 13: nominal success 1 with gt_err <= 0.05 m over the six clips, and robust success
    >= 0.98 over 32 trials per clip of a seed that neither chose the checkpoint nor made Table 1."""
    saved = json.loads((UNIFIED / path.stem / "eval.json").read_text())
    assert saved["success"] == 1.0 and saved["gt_err"] <= 0.05
    r = json.loads((UNIFIED / path.stem / "eval_robust.json").read_text())
    assert r["perturbed_eval"]["trials"] >= 32 and r["perturbed_eval"]["seed"] != 0
    assert len(r["clips"]) >= 6 and r["robust_success"] >= 0.98


ROOT = Path(__file__).resolve().parent.parent  # the table's paths are relative to it
TABLE = ROOT / "results" / "table1.csv"
TABLE_ROWS = list(csv.DictReader(open(TABLE))) if TABLE.is_file() else []
UNIFIED_ROWS = [r for r in TABLE_ROWS if not r["experiment"].startswith("Stage 1")]


def test_table1_is_committed_with_every_row():
    names = {r["experiment"] for r in TABLE_ROWS}
    for name in ("Stage 2: BC w/o DAgger", "Stage 2: BC 75%, DAgger 25%",
                 "Stage 2: BC 25%, DAgger 75%", "Stage 3: BC w/o DAgger + PPO",
                 "Stage 3: BC 75%, DAgger 25% + PPO", "Stage 3: BC 25%, DAgger 75% + PPO",
                 "Baseline: Direct PPO w/o BC"):  # fmt: skip
        assert name in names, name


@pytest.mark.parametrize(
    "row", UNIFIED_ROWS, ids=[f"{r['experiment']} seed{r['seed']}" for r in UNIFIED_ROWS]
)
def test_committed_table1_row_reproduces_with_polymimic_eval(row, assert_reproduces):
    fresh = evaluate_checkpoint(ROOT / row["checkpoint"])
    saved = {"success": float(row["success"]), "clips": {}}
    for clip in fresh["clips"]:
        saved["clips"][clip] = {
            "success": bool(int(row[f"{clip}_success"])),
            "gt_err": float(row[f"{clip}_gt_err"]),
        }
    assert_reproduces(fresh, saved)
    assert fresh["gt_err"] == pytest.approx(float(row["gt_err"]), abs=1e-3)


def test_track_policy_is_the_accad31_release_with_its_evaluations():
    """The shipped ACCAD-31 policy is its results/ checkpoint byte for byte, covers all 31
    takes, and its committed evaluations are what issue 14's note reports: 30 of 31 takes
    tracked nominally, robust 0.948 over 16 trials of trial seed 1 (issue 14's >= 0.95 per
    take is not met yet; this pins the release against a worse replacement)."""
    from polymimic.dataset import track_policy

    ckpt = track_policy()
    assert ckpt == UNIFIED / f"{TRACK['model']}.pt"
    assert ckpt.read_bytes() == (ROOT / TRACK["source"]).read_bytes()
    folder = UNIFIED / TRACK["model"]
    nominal = json.loads((folder / "eval.json").read_text())
    assert len(nominal["clips"]) == 31 and nominal["success"] >= 30 / 31
    r = json.loads((folder / "eval_robust.json").read_text())
    assert r["perturbed_eval"]["trials"] >= 16 and r["perturbed_eval"]["seed"] != 0
    assert set(r["clips"]) == set(nominal["clips"]) and r["robust_success"] >= 0.94


DEMO = INDEX["demo"]
DEMO_TABLE = ROOT / DEMO.get("table", "results/table1.csv")  # the table the demo is the best of


def _rank(row: dict) -> tuple:
    """Table 1's best: robust success first (where the table has it), then success, gt_err."""
    return (float(row.get("robust_success") or 0), float(row["success"]), -float(row["gt_err"]))


def test_demo_evaluates_the_best_unified_policy_and_renders_each_clip(tmp_path, capsys):
    from polymimic.cli import main

    name, ckpt = demo_policy()  # the released-models index names it
    rows = [
        r for r in csv.DictReader(open(DEMO_TABLE)) if not r["experiment"].startswith("Stage 1")
    ]
    best = max(rows, key=_rank)
    assert best["experiment"] == name  # Table 1's best, shipped byte for byte
    assert int(best["seed"]) == DEMO.get("seed", 0)
    assert (ROOT / best["checkpoint"]).read_bytes() == ckpt.read_bytes()
    args = ["demo", "--out", str(tmp_path), "--seconds", "0.2", "--width", "64", "--height", "48"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert name in out and ckpt.name in out
    clips = ("walk", "skip_to_stand", "crouch", "crouch_to_lie", "swing", "crawl")
    for clip in clips:
        assert (tmp_path / f"{clip}.mp4").stat().st_size > 0
    # the printed table is Table 1's row (to another CPU's rounding: see conftest)
    lines = [line.split() for line in out.splitlines()]
    printed = {w[0]: float(w[1]) for w in lines if len(w) > 1 and f"{w[0]}_gt_err" in best}
    assert set(printed) == set(clips)
    for clip, gt_err in printed.items():
        assert gt_err == pytest.approx(float(best[f"{clip}_gt_err"]), abs=1e-3)


def test_demo_clips_shows_only_the_clips_named(tmp_path, capsys):
    from polymimic.cli import main

    args = ["demo", "--clips", "crawl", "--out", str(tmp_path), "--seconds", "0.2"]
    assert main([*args, "--width", "64", "--height", "48"]) == 0
    assert [p.name for p in tmp_path.glob("*.mp4")] == ["crawl.mp4"]
    assert "crawl" in capsys.readouterr().out
    assert main(["demo", "--clips", "no_such_clip", "--out", str(tmp_path)]) == 2


ROBUST_TABLE = json.loads((ROOT / "results" / "table1_robust" / "table1.json").read_text())


@pytest.mark.parametrize("experiment", ["Baseline: Direct PPO w/o BC, 33 M samples"])
def test_robust_table1_row_reproduces_with_its_perturbed_trials(experiment, assert_reproduces):
    """A row of the robust Table 1 (results/table1_robust/), nominal and its 16 perturbed trials
    per clip of trial seed 0, from its committed checkpoint. One row: each costs ~30 s
    (measured beside other work), and the released unified policies' own tests cover the
    stage-3 checkpoints."""
    trials = ROBUST_TABLE["info"]["eval_trials"]
    for row in ROBUST_TABLE["rows"][experiment]:
        fresh = evaluate_checkpoint(
            ROOT / row["checkpoint"], perturbed=PerturbedEvalConfig(trials=trials, seed=0)
        )
        clips = {c: {"success": s, "gt_err": e} for c, (s, e) in row["clips"].items()}
        assert_reproduces(fresh, {"success": row["success"], "clips": clips})
        for clip, robust in row["clips_robust"].items():  # the table keeps no robust gt_err
            assert fresh["clips"][clip]["robust_success"] == pytest.approx(robust, abs=1 / trials)
        assert fresh["robust_success"] == pytest.approx(row["robust_success"], abs=1 / trials)
