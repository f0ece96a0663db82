"""The training skeleton shared by PPO (stages 1 and 3) and distillation (stage 2).

A run lives in one folder: ``config.json`` (resolved), ``checkpoints/last.pt`` and ``best.pt``
(atomic), ``metrics.csv``, ``tb/`` (TensorBoard), ``eval_best.json`` and, once finished,
``summary.json``. ``resume=True`` continues from ``checkpoints/last.pt`` with nothing lost beyond
it: counters, best evaluation and random state travel in every checkpoint. Every file a run
rewrites is rewritten atomically; the temporary files of writes a kill interrupted are removed
when a run starts in the folder again. A learner that diverges (a FloatingPointError from
``iterate`` or a save: non-finite loss, gradients or weights) stops the run with stop_reason
"diverged" before anything non-finite is saved: ``checkpoints/last.pt`` stays the last good one.
Under ``torchrun`` each rank trains on its own environments; rank 0 alone evaluates, logs and
writes, and its decision to stop is broadcast (wall clocks differ across ranks).
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from polymimic.errors import UserError
from polymimic.learn import distributed
from polymimic.learn.config import config_to_dict
from polymimic.policy.checkpoint import check_obs_layout, load_checkpoint, save_checkpoint
from polymimic.utils import atomic_write, check_output_dir, remove_stale_tmp


@dataclass(frozen=True)
class Schedule:
    """When a run evaluates, checkpoints and stops; a budget of 0 is no limit."""

    max_iterations: int
    eval_every: int
    save_every: int
    max_samples: int = 0
    max_minutes: float = 0.0
    stop_on_success: bool = False  # stop at an evaluation with success 1 and gt_err <= target
    target_gt_err: float = 0.0
    target_robust_success: float = 1.0  # ... and, when it ran perturbed trials, this many pass

    def evaluates(self, iteration: int) -> bool:
        return iteration % self.eval_every == 0 or iteration == self.max_iterations

    def saves(self, iteration: int) -> bool:
        return iteration % self.save_every == 0

    def stop_reason(
        self, iteration: int, samples: int, wall_s: float, last_eval: dict
    ) -> str | None:
        """Why the run stops after this iteration (None: it goes on)."""
        if (
            self.stop_on_success
            and iteration % self.eval_every == 0
            and last_eval.get("success") == 1.0
            and last_eval.get("gt_err", 1.0) <= self.target_gt_err
            and last_eval.get("robust_success", 1.0) >= self.target_robust_success
        ):
            return "success"
        if self.max_samples and samples >= self.max_samples:
            return "max_samples"
        if self.max_minutes and wall_s >= self.max_minutes * 60:
            return "max_minutes"
        if iteration >= self.max_iterations:
            return "max_iterations"
        return None

    def iteration_budget(self, samples_per_iteration: int) -> int:
        """The iterations the iteration and sample budgets allow, whichever is fewer."""
        if self.max_samples:
            return min(self.max_iterations, math.ceil(self.max_samples / samples_per_iteration))
        return self.max_iterations

    def progress(
        self,
        iteration: int,
        wall_s: float,
        seconds_per_iteration: float,
        samples_per_iteration: int,
    ) -> tuple[float, float, str]:
        """(position, total, unit) of the budget that binds: iterations ("it"), or elapsed
        minutes of max_minutes ("min") when at this rate the wall clock ends the run first."""
        iterations = self.iteration_budget(samples_per_iteration)
        if self.max_minutes and seconds_per_iteration > 0:
            left_s = self.max_minutes * 60 - wall_s
            if iteration + left_s / seconds_per_iteration < iterations:
                return min(wall_s / 60, self.max_minutes), self.max_minutes, "min"
        return iteration, iterations, "it"


class ProgressBar:
    """A tqdm bar over iterations, or over minutes while the wall-clock budget binds."""

    MINUTES_FORMAT = "{l_bar}{bar}| {n:.2f}/{total:g} min [{elapsed}{postfix}]"

    def __init__(self, desc: str, total: int, initial: int, disable: bool):
        self.bar = tqdm(
            total=total, initial=initial, desc=desc, disable=disable, dynamic_ncols=True
        )
        self.unit = "it"

    def show(self, position: float, total: float, unit: str, **postfix) -> None:
        if self.bar.disable:
            return
        if unit != self.unit:
            self.unit = unit
            self.bar.bar_format = self.MINUTES_FORMAT if unit == "min" else None
        self.bar.total = total
        self.bar.n = position
        self.bar.set_postfix(postfix)  # redraws

    def close(self) -> None:
        self.bar.close()


def _complete(row: dict) -> bool:
    """False for a CSV row cut short (a kill mid-append): a missing or an extra field."""
    return None not in row and None not in row.values()


class MetricsLog:
    """metrics.csv with a fixed header from the first row; truncated to a checkpoint on resume.

    The truncation rewrites the file atomically: a kill during it leaves the old file whole.
    """

    def __init__(self, path: Path, keep_until_iteration: int | None = None):
        self.path = Path(path)
        self.header: list[str] | None = None
        if self.path.exists() and keep_until_iteration is not None:
            with open(self.path, newline="") as f:
                rows = [
                    r
                    for r in csv.DictReader(f)
                    if _complete(r) and int(float(r["iteration"])) <= keep_until_iteration
                ]
            if rows:
                header = self.header = list(rows[0].keys())
                atomic_write(self.path, lambda tmp: _write_csv(tmp, header, rows))
            else:
                self.path.unlink()
        elif self.path.exists():
            self.path.unlink()

    def write(self, row: dict) -> None:
        new = self.header is None
        if new:
            self.header = list(row.keys())
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.header, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)


def _write_csv(path, header: list[str], rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=header)
        w.writeheader()
        w.writerows(rows)


def improves(ev: dict, best: dict | None) -> bool:
    """Higher robust success first (when both evaluations ran perturbed trials), then higher
    nominal success, then lower nominal gt_err."""

    robust = "robust_success" in ev  # a best without it ranks below any robust figure

    def key(e: dict) -> tuple:
        return ((e.get("robust_success", -1.0),) if robust else ()) + (e["success"], -e["gt_err"])

    return best is None or key(ev) > key(best)


def to_cpu(obj):
    """A (nested) state dict with every tensor copied to the CPU (a no-op for CPU tensors)."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


class Trainer:
    """One run: its folder, counters, loop, budgets, logs and best checkpoint.

    A subclass's ``__init__`` calls ``super().__init__``, then ``_resume_state`` (before building
    anything), ``_init_process`` (threads, process group, seed), builds ``cfg``, ``env`` and
    ``device`` and its networks, calls ``_resume`` when resuming, and ``_open_run_folder`` last.
    It implements what differs: ``schedule``, ``samples_per_rank_iteration``,
    ``progress_label``, ``iterate``, ``payload``, ``restore``, ``evaluate`` and, where not every
    evaluation may become the best, ``is_best_candidate``; where it ranks evaluations its own
    way, ``selection_key`` (with ``eval_columns`` and ``summary_extras`` to log what it used).
    """

    bar_metrics: dict[str, str] = {}  # progress-bar label -> metrics-row key

    def __init__(self, run_dir: str | Path, show_progress: bool):
        self.run_dir = Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.show_progress = show_progress
        self.main = True
        self.iteration = 0
        self.samples = 0
        self.wall = 0.0
        self.best: dict | None = None
        self.saved_iteration: int | None = None  # of checkpoints/last.pt

    # ---------------------------------------------------------------- what a subclass defines
    @property
    def schedule(self) -> Schedule:
        raise NotImplementedError

    @property
    def samples_per_rank_iteration(self) -> int:
        raise NotImplementedError

    @property
    def progress_label(self) -> str:
        raise NotImplementedError

    def iterate(self, obs: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """One collect + update from obs: the next obs and this iteration's metrics columns."""
        raise NotImplementedError

    def payload(self) -> dict:
        """The checkpoint's content beyond the counters, every tensor on the CPU."""
        raise NotImplementedError

    def restore(self, state: dict) -> None:
        """Load networks and optimisers from a checkpoint of this run."""
        raise NotImplementedError

    def evaluate(self) -> dict:
        raise NotImplementedError

    def is_best_candidate(self) -> bool:
        """Whether the policy evaluated now may become the run's best."""
        return True

    def eval_columns(self, ev: dict | None) -> dict:
        """A subclass's metrics columns of an evaluation (``ev`` None: their blank cells, in
        the rows without one)."""
        return {}

    def summary_extras(self) -> dict:
        """A subclass's entries of ``summary.json`` beyond the counters and the best."""
        return {}

    def selection_key(self, ev: dict) -> tuple | None:
        """A subclass's own ranking of evaluations for the best checkpoint (the higher key
        wins; kept in ``best["rank"]``), or None for :func:`improves`'."""
        return None

    # ---------------------------------------------------------------- run folder
    def _resume_state(self, resume: bool) -> dict | None:
        """``checkpoints/last.pt`` to continue from; refuses a fresh start over a checkpoint."""
        check_output_dir(self.run_dir, "run folder")
        last = self.ckpt_dir / "last.pt"
        if resume:
            if not last.exists():
                raise UserError(f"{last}: nothing to resume (no checkpoint in {self.run_dir})")
            return load_checkpoint(last)
        if last.exists():
            raise UserError(
                f"{self.run_dir}: run folder has a checkpoint; use --resume or a new --run"
            )
        return None

    def _init_process(self, device: torch.device, threads: int, seed: int) -> int:
        """Torch threads, the data-parallel process group and this rank's seed; returns the
        rank's seed offset (each rank's environments differ)."""
        if threads:
            torch.set_num_threads(threads)
        distributed.init_from_env(device)
        self.main = distributed.is_main()
        seed_offset = 1000 * distributed.rank()
        torch.manual_seed(seed + seed_offset)
        return seed_offset

    def _resume(self, state: dict) -> None:
        last = str(self.run_dir / "checkpoints" / "last.pt")
        check_obs_layout(state.get("obs_layout"), self.env.obs_layout, last, "this environment")
        try:
            self.restore(state)
            self._restore_progress(state)
        except (KeyError, RuntimeError, TypeError, ValueError) as e:  # shapes, keys, types
            what = (str(e).strip().splitlines() or [""])[0][:200]
            raise UserError(
                f"{last}: not a polymimic checkpoint of this run ({type(e).__name__}: {what})"
            ) from None
        self.saved_iteration = self.iteration

    def _open_run_folder(self, resumed: bool) -> None:
        """Rank 0: config.json, metrics.csv (cut back to the checkpoint on resume) and tb/."""
        if not self.main:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        for folder in (self.run_dir, self.ckpt_dir):
            remove_stale_tmp(folder)
        text = json.dumps(config_to_dict(self.cfg), indent=2)
        atomic_write(self.run_dir / "config.json", lambda t: Path(t).write_text(text))
        self.metrics = MetricsLog(self.run_dir / "metrics.csv", self.iteration if resumed else None)
        # imported here: tensorboard is heavy, and only rank 0 of a training run needs it
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=self.iteration or None)

    # ---------------------------------------------------------------- checkpoints
    def save(self, name: str = "last.pt") -> Path:
        """Write a checkpoint; a FloatingPointError (nothing written) for non-finite tensors."""
        path = save_checkpoint(self.ckpt_dir / name, {**self.payload(), **self._progress_state()})
        if name == "last.pt":
            self.saved_iteration = self.iteration
        return path

    def _progress_state(self) -> dict:
        """Counters, best evaluation and random state, for the checkpoints."""
        out = {
            "iteration": self.iteration,
            "samples": self.samples,
            "wall_s": self.wall,
            "best": json.dumps(self.best) if self.best else "",
            "rng": torch.get_rng_state(),
        }
        if self.device.type == "cuda":  # actions and minibatches are drawn on the device
            out["cuda_rng"] = torch.cuda.get_rng_state(self.device)
        if (starts := self.env.start_sampler) is not None:
            out["start_sampler"] = starts.state_dict()
        return out

    def _restore_progress(self, state: dict) -> None:
        self.iteration = int(state["iteration"])
        self.samples = int(state["samples"])
        self.wall = float(state.get("wall_s", 0.0))
        self.best = json.loads(state["best"]) if state.get("best") else None
        torch.set_rng_state(state["rng"])
        if self.device.type == "cuda" and "cuda_rng" in state:
            torch.cuda.set_rng_state(state["cuda_rng"], self.device)
        if (starts := self.env.start_sampler) is not None and "start_sampler" in state:
            starts.load_state_dict(state["start_sampler"])

    def _record_best(self, ev: dict) -> None:
        """Make ``ev`` the run's best: its summary, ``checkpoints/best.pt``, ``eval_best.json``."""
        previous = self.best
        self.best = {
            "iteration": self.iteration,
            "samples": self.samples,
            "wall_s": self.wall,
            "success": ev["success"],
            "gt_err": ev["gt_err"],
            **({"robust_success": ev["robust_success"]} if "robust_success" in ev else {}),
            **({"rank": list(key)} if (key := self.selection_key(ev)) is not None else {}),
        }
        try:
            self.save("best.pt")
        except FloatingPointError:
            self.best = previous
            raise
        text = json.dumps(ev, indent=2)
        atomic_write(self.run_dir / "eval_best.json", lambda t: Path(t).write_text(text))

    # ---------------------------------------------------------------- loop
    def _log_eval(self, row: dict, final: bool = False) -> dict:
        """Evaluate into row; a candidate that improves (or, final, the first) becomes best."""
        ev = self.evaluate()
        row.update(eval_success=ev["success"], eval_gt_err=round(ev["gt_err"], 5))
        if "robust_success" in ev:  # the perturbed evaluation (cfg.eval_trials > 0)
            row["eval_robust_success"] = ev["robust_success"]
        row.update(self.eval_columns(ev))
        for name, c in ev["clips"].items():
            self.tb.add_scalar(f"eval_clip/{name}_gt_err", c["gt_err"], self.iteration)
        if (final and self.best is None) or (self.is_best_candidate() and self._improves(ev)):
            self._record_best(ev)
        return ev

    def _improves(self, ev: dict) -> bool:
        key = self.selection_key(ev)
        if key is None:
            return improves(ev, self.best)
        return self.best is None or "rank" not in self.best or key > tuple(self.best["rank"])

    def _sim_divergences(self) -> int:
        """Envs the simulator has reported diverged (and reset) so far, summed over ranks."""
        count = torch.tensor(float(self.env.sim.divergence_count), device=self.device)
        return round(float(distributed.all_reduce_mean(count)) * distributed.world_size())

    def _start_metrics(self) -> dict:
        """How far the failure-weighted start draw has moved from the uniform one (if on)."""
        starts = self.env.start_sampler
        return {} if starts is None else {"starts_shift": round(starts.shift_from_uniform(), 4)}

    def _log_row(self, row: dict) -> None:
        for k, v in row.items():
            if k != "iteration" and isinstance(v, int | float) and math.isfinite(v):
                self.tb.add_scalar(k, v, self.iteration)
        self.metrics.write(row)

    def train(self) -> dict:
        """Iterate until a budget ends the run; rank 0 evaluates, logs and checkpoints."""
        schedule = self.schedule
        world = distributed.world_size()
        samples_per_iteration = self.samples_per_rank_iteration * world
        obs = self.env.reset()
        start_iteration, start_wall, t0 = self.iteration, self.wall, time.perf_counter()
        bar = ProgressBar(
            self.progress_label,
            schedule.iteration_budget(samples_per_iteration),
            self.iteration,
            disable=not (self.show_progress and self.main),
        )
        last_eval: dict = {}
        diverged: str | None = None  # what went non-finite
        sim_diverged = self._sim_divergences()
        stop = schedule.stop_reason(self.iteration, self.samples, self.wall, last_eval)
        while stop is None:
            it_start = time.perf_counter()
            try:
                obs, metrics = self.iterate(obs)
            except FloatingPointError as e:  # raised on every rank alike (the checks all-reduce)
                stop, diverged = "diverged", str(e)
                break
            t_iter = time.perf_counter() - it_start
            sim_before, sim_diverged = sim_diverged, self._sim_divergences()
            self.iteration += 1
            self.samples += samples_per_iteration
            self.wall = start_wall + (time.perf_counter() - t0)
            row = {
                "iteration": self.iteration,
                "samples": self.samples,
                "wall_s": round(self.wall, 2),
                "samples_per_s": round(samples_per_iteration / t_iter, 1),
                "sim_diverged": sim_diverged - sim_before,  # envs reset after a divergence
                **metrics,
                **self._start_metrics(),
                "eval_success": "",  # filled on evaluation iterations (fixes the CSV header)
                "eval_gt_err": "",
                **({"eval_robust_success": ""} if self.cfg.eval_trials else {}),
                **self.eval_columns(None),
            }
            if self.main:
                try:
                    if schedule.evaluates(self.iteration):
                        last_eval = self._log_eval(row)
                    self._log_row(row)
                    if schedule.saves(self.iteration):
                        self.save()
                except FloatingPointError as e:  # a save refused non-finite weights
                    stop, diverged = "diverged", str(e)
                else:
                    stop = schedule.stop_reason(self.iteration, self.samples, self.wall, last_eval)
            stop, diverged = distributed.broadcast_object((stop, diverged))
            seconds_per_iteration = (self.wall - start_wall) / (self.iteration - start_iteration)
            bar.show(
                *schedule.progress(
                    self.iteration, self.wall, seconds_per_iteration, samples_per_iteration
                ),
                sps=f"{row['samples_per_s']:.0f}",
                **{label: f"{row[key]:.3f}" for label, key in self.bar_metrics.items()},
                succ=f"{last_eval.get('success', math.nan):.2f}",
                gt=f"{last_eval.get('gt_err', math.nan):.3f}",
            )
        bar.close()
        if self.main and self.best is None and not diverged:
            self._log_eval({}, final=True)  # no evaluation counted: best is the final policy
        summary = {
            "stop_reason": stop,
            "iteration": self.iteration,
            "samples": self.samples,
            "wall_s": round(self.wall, 1),
            "world_size": world,
            "best": self.best,
            **self.summary_extras(),
        }
        if diverged:
            summary["diverged"] = diverged
            summary["checkpoint_iteration"] = self.saved_iteration  # last.pt, the last good one
        if self.main:
            if not diverged:
                self.save()
            self.tb.close()
            text = json.dumps(summary, indent=2)
            atomic_write(self.run_dir / "summary.json", lambda t: Path(t).write_text(text))
        return summary
