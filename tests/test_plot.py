"""`polymimic plot RUN...`: training curves from synthetic metrics.csv files as a PNG."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from polymimic.cli import main
from polymimic.errors import UserError
from polymimic.eval import plots
from polymimic.eval.plots import plot_runs, plot_success, read_metrics


def write_metrics(run_dir, iterations=12, eval_every=3, seed=0, robust=False):
    """A metrics.csv shaped like the trainer's: eval columns only on eval iterations;
    ``robust``: with the perturbed evaluation's column too."""
    rng = np.random.default_rng(seed)
    run_dir.mkdir(parents=True, exist_ok=True)
    header = ["iteration", "samples", "wall_s", "reward", "r_gp", "r_gr", "eval_success"]
    header.append("eval_gt_err")
    if robust:
        header.append("eval_robust_success")
    with open(run_dir / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=header)
        w.writeheader()
        for it in range(1, iterations + 1):
            row = {
                "iteration": it,
                "samples": 512 * it,
                "wall_s": round(1.7 * it, 2),
                "reward": 0.2 + 0.05 * it + 0.01 * rng.standard_normal(),
                "r_gp": 0.3 + 0.04 * it,
                "r_gr": 0.1 + 0.02 * it,
                "eval_success": "",
                "eval_gt_err": "",
            }
            if it % eval_every == 0:
                row["eval_success"] = min(1.0, it / iterations)
                row["eval_gt_err"] = 0.3 * math.exp(-it / 5)
            if robust:
                row["eval_robust_success"] = "" if it % eval_every else 0.5 + 0.02 * it
            w.writerow(row)
    return run_dir


def read_png(path):
    import matplotlib.image as mpimg

    return mpimg.imread(str(path))


def assert_non_blank(img):
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    rgb = img[..., :3]
    assert float(rgb.std()) > 0.02  # lines and text on the white background
    assert float(rgb.min()) < 0.5  # some dark pixels (axes, text)


# y of write_metrics's columns at iteration `it` of `n` (reward has noise: its x only)
CURVES = {
    "eval_success": lambda it, n: np.minimum(1.0, it / n),
    "eval_gt_err": lambda it, n: 0.3 * np.exp(-it / 5),
    "r_gp": lambda it, n: 0.3 + 0.04 * it,
    "r_gr": lambda it, n: 0.1 + 0.02 * it,
    "eval_robust_success": lambda it, n: 0.5 + 0.02 * it,
}


def test_plot_command_draws_every_metric_of_every_run(tmp_path, capsys, monkeypatch):
    figures = []
    save = plots._save

    def keep(fig, out):
        figures.append(fig)
        return save(fig, out)

    monkeypatch.setattr(plots, "_save", keep)
    a = write_metrics(tmp_path / "run_a", seed=0)
    b = write_metrics(tmp_path / "run_b", iterations=8, eval_every=2, seed=1)
    out = tmp_path / "plots" / "curves.png"
    assert main(["plot", str(a), str(b), "--out", str(out), "--x", "samples"]) == 0
    assert out.is_file() and out.stat().st_size > 1000
    assert "wrote" in capsys.readouterr().out
    assert_non_blank(read_png(out))

    (fig,) = figures
    panels = [ax for ax in fig.axes if ax.axison]
    assert len(fig.axes) == 6  # a 2 x 3 grid, the last cell empty
    assert [ax.get_title() for ax in panels] == ["eval_success", "eval_gt_err", "reward", "r_gp",
                                                 "r_gr"]  # fmt: skip
    for ax in panels:
        key = ax.get_title()
        assert ax.get_xlabel() == "samples"
        lines = {line.get_label(): line for line in ax.get_lines()}
        assert set(lines) == {"run_a", "run_b"}
        for name, n, every in (("run_a", 12, 3), ("run_b", 8, 2)):
            its = np.arange(1, n + 1)
            if key.startswith("eval"):
                its = its[its % every == 0]  # evaluations only where the run made them
            np.testing.assert_array_equal(lines[name].get_xdata(), 512 * its)
            if key in CURVES:
                np.testing.assert_allclose(lines[name].get_ydata(), CURVES[key](its, n))


def test_plot_adds_the_robust_panel_where_a_run_has_perturbed_evaluations(tmp_path, monkeypatch):
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, out: figures.append(fig) or Path(out))
    plain = write_metrics(tmp_path / "plain")
    robust = write_metrics(tmp_path / "robust", robust=True)
    plot_runs([plain, robust], tmp_path / "c.png")
    plot_runs([plain], tmp_path / "p.png")
    both, plain_only = ([ax for ax in f.axes if ax.axison] for f in figures)
    assert [ax.get_title() for ax in both][:3] == ["eval_success", "eval_robust_success",
                                                   "eval_gt_err"]  # fmt: skip
    (line,) = both[1].get_lines()  # the plain run has no perturbed evaluation to draw
    assert line.get_label() == "robust"
    np.testing.assert_array_equal(line.get_xdata(), [3, 6, 9, 12])
    np.testing.assert_allclose(line.get_ydata(), 0.5 + 0.02 * np.array([3, 6, 9, 12]))
    assert "eval_robust_success" not in [ax.get_title() for ax in plain_only]


def test_plot_functions_and_missing_metrics(tmp_path):
    run = write_metrics(tmp_path / "run")
    rows = read_metrics(run)
    assert len(rows) == 12 and math.isnan(rows[0]["eval_success"])
    assert rows[2]["eval_success"] == pytest.approx(0.25)
    out = plot_success({"expert": run}, tmp_path / "success.png", title="walk")
    assert_non_blank(read_png(out))
    assert plot_runs([run], tmp_path / "one.png").is_file()

    with pytest.raises(UserError, match="no metrics.csv"):
        plot_runs([tmp_path / "nowhere"], tmp_path / "x.png")
    assert main(["plot", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.png")]) == 2
    assert not (tmp_path / "x.png").exists()
