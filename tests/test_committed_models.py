"""The committed experts reproduce their committed evaluation results."""

import json
from pathlib import Path

import pytest

from polymimic.eval.evaluate import evaluate_checkpoint

MODELS = Path(__file__).resolve().parent.parent / "models" / "experts"
EXPERTS = sorted(p for p in MODELS.glob("*.pt") if (MODELS / p.stem / "eval.json").is_file())


@pytest.mark.parametrize("path", EXPERTS, ids=[p.stem for p in EXPERTS])
def test_committed_expert_reproduces_its_results(path):
    saved = json.loads((MODELS / path.stem / "eval.json").read_text())
    fresh = evaluate_checkpoint(path)
    assert fresh["success"] == saved["success"]
    for clip, c in saved["clips"].items():
        assert fresh["clips"][clip]["gt_err"] == pytest.approx(c["gt_err"], abs=1e-6)
        assert fresh["clips"][clip]["gt_err_max"] == pytest.approx(c["gt_err_max"], abs=1e-6)


def test_walk_expert_meets_the_goal():
    saved = json.loads((MODELS / "walk" / "eval.json").read_text())
    assert saved["success"] == 1.0 and saved["clips"]["walk"]["gt_err"] <= 0.06
