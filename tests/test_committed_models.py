"""The committed experts, Table 1 and the demo reproduce their committed evaluation results."""

import csv
import json
from pathlib import Path

import pytest

from polymimic.dataset import SHIPPED_EXPERTS, demo_policy
from polymimic.eval.core import PerturbedEvalConfig
from polymimic.eval.evaluate import evaluate_checkpoint

MODELS = SHIPPED_EXPERTS
EXPERTS = sorted(p for p in MODELS.glob("*.pt") if (MODELS / p.stem / "eval.json").is_file())


@pytest.mark.parametrize("path", EXPERTS, ids=[p.stem for p in EXPERTS])
def test_committed_expert_reproduces_its_results(path):
    """Nominal and, where recorded, the perturbed trials of the same seed, to 1e-6."""
    saved = json.loads((MODELS / path.stem / "eval.json").read_text())
    perturbed = None
    if "perturbed_eval" in saved:
        p = saved["perturbed_eval"]
        perturbed = PerturbedEvalConfig(trials=p["trials"], seed=p["seed"], pushes=p["pushes"])
    fresh = evaluate_checkpoint(path, perturbed=perturbed)
    assert fresh["success"] == saved["success"]
    for clip, c in saved["clips"].items():
        f = fresh["clips"][clip]
        assert f["gt_err"] == pytest.approx(c["gt_err"], abs=1e-6)
        assert f["gt_err_max"] == pytest.approx(c["gt_err_max"], abs=1e-6)
        if perturbed is not None:
            assert f["robust_success"] == c["robust_success"]
            assert f["robust_gt_err"] == pytest.approx(c["robust_gt_err"], abs=1e-6)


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
def test_committed_table1_row_reproduces_with_polymimic_eval(row):
    fresh = evaluate_checkpoint(ROOT / row["checkpoint"])
    assert fresh["success"] == pytest.approx(float(row["success"]), abs=1e-9)
    assert fresh["gt_err"] == pytest.approx(float(row["gt_err"]), abs=1e-6)
    for clip, c in fresh["clips"].items():
        assert c["success"] == bool(int(row[f"{clip}_success"]))
        assert c["gt_err"] == pytest.approx(float(row[f"{clip}_gt_err"]), abs=2e-6)


def test_demo_evaluates_the_best_unified_policy_and_renders_each_clip(tmp_path, capsys):
    from polymimic.cli import main

    name, ckpt = demo_policy()  # the released-models index names it
    row = next(r for r in UNIFIED_ROWS if r["experiment"] == name)
    assert all(float(r["success"]) <= float(row["success"]) for r in UNIFIED_ROWS)
    best = max(UNIFIED_ROWS, key=lambda r: (float(r["success"]), -float(r["gt_err"])))
    assert row is best and ROOT / row["checkpoint"] == ckpt  # Table 1's best, shipped
    args = ["demo", "--out", str(tmp_path), "--seconds", "0.2", "--width", "64", "--height", "48"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert name in out and ckpt.name in out
    for clip in ("walk", "skip_to_stand", "crouch", "crouch_to_lie", "swing", "crawl"):
        assert (tmp_path / f"{clip}.mp4").stat().st_size > 0
        assert f"{float(row[clip + '_gt_err']):.4f}" in out  # the printed table is Table 1's
