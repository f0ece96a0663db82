"""Training curves from run folders' metrics.csv, as PNG (headless matplotlib)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from polymimic.errors import UserError
from polymimic.utils import atomic_write


def read_metrics(run_dir: str | Path) -> list[dict[str, float]]:
    path = Path(run_dir) / "metrics.csv"
    if not path.is_file():
        raise UserError(f"{path}: no metrics.csv in run folder {run_dir}")
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            row = {}
            for k, v in r.items():
                try:
                    row[k] = float(v) if v not in ("", None) else math.nan
                except ValueError:
                    row[k] = math.nan
            rows.append(row)
    if not rows:
        raise UserError(f"{path}: metrics.csv is empty")
    return rows


def _series(rows, x: str, y: str):
    pts = [(r[x], r[y]) for r in rows if y in r and not math.isnan(r.get(y, math.nan))]
    return [p[0] for p in pts], [p[1] for p in pts]


def _save(fig, out: str | Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out = Path(out)
    atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=100, format=out.suffix[1:] or "png"))
    plt.close(fig)
    return out


ROBUST = "eval_robust_success"  # the periodic perturbed evaluation, where a run made one


def plot_runs(run_dirs: list[str | Path], out: str | Path, x: str = "iteration") -> Path:
    """One PNG: eval success, robust success (where a run has it), eval gt_err, mean reward
    and each reward term against x."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = {Path(d).name or str(d): read_metrics(d) for d in run_dirs}
    terms = sorted({k for rows in runs.values() for k in rows[0] if k.startswith("r_")})
    robust = [ROBUST] if any(_series(rows, x, ROBUST)[0] for rows in runs.values()) else []
    panels = ["eval_success", *robust, "eval_gt_err", "reward", *terms]
    ncol = 3
    nrow = math.ceil(len(panels) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(5 * ncol, 3.2 * nrow), squeeze=False)
    for ax, key in zip(axes.flat, panels, strict=False):
        for name, rows in runs.items():
            xs, ys = _series(rows, x, key)
            if xs:
                ax.plot(xs, ys, label=name, marker="o" if key.startswith("eval") else None, ms=3)
        ax.set_title(key)
        ax.set_xlabel("epoch" if x == "iteration" else x)
        ax.grid(alpha=0.3)
        if key == "eval_gt_err":
            ax.set_ylabel("m")
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    axes[0, 0].legend(fontsize=8)
    return _save(fig, out)


def plot_success(run_dirs: dict[str, str | Path], out: str | Path, title: str = "") -> Path:
    """Tracking success rate against epoch for several runs (the paper's Figures 2-5), and
    beside it the eval gt_err of the same evaluations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax_gt) = plt.subplots(1, 2, figsize=(11, 4))
    for label, d in run_dirs.items():
        metrics = read_metrics(d)
        xs, ys = _series(metrics, "iteration", "eval_success")
        ax.plot(xs, ys, marker="o", ms=3, label=label)
        xs, ys = _series(metrics, "iteration", "eval_gt_err")
        ax_gt.plot(xs, ys, marker="o", ms=3, label=label)
    ax.set_xlabel("epoch")
    ax.set_ylabel("tracking success rate")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    ax_gt.set_xlabel("epoch")
    ax_gt.set_ylabel("eval gt_err (m, log scale)")
    ax_gt.set_yscale("log")
    ax_gt.axhline(0.065, color="grey", ls="--", lw=1)
    ax_gt.grid(alpha=0.3, which="both")
    ax_gt.set_title("eval gt_err (dashed: 0.065 m)")
    fig.tight_layout()
    return _save(fig, out)
