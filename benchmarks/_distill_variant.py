"""A released stage-2 distillation's config with another student size, seed or teachers, for a
sample budget instead of its minutes (the issue-14 comparisons of benchmarks/)."""

from __future__ import annotations

import json
from pathlib import Path

from polymimic.configs import from_dict, merge
from polymimic.learn.config import DistillConfig
from polymimic.learn.distill import DistillTrainer


def variant_config(
    config_json: Path,
    iterations: int,
    threads: int,
    hidden: tuple[int, ...] | None = None,
    seed: int | None = None,
    experts: dict[str, str] | None = None,
) -> DistillConfig:
    """``config_json``'s run for ``iterations`` (8,192 samples each) on ``threads``; ``hidden``:
    the actor's and critic's layers; ``seed``: the run's; ``experts``: teachers
    that replace the clips' own."""
    base = json.loads(config_json.read_text())
    changes: dict = {
        "max_minutes": 0.0,
        "max_iterations": iterations,
        "threads": threads,
        "env": {"sim": {"nthread": threads}},
    }
    if hidden:
        changes["policy"] = {"actor_hidden": hidden, "critic_hidden": hidden}
    if seed is not None:
        changes["seed"] = seed  # the env's seed derives from it (DistillConfig refuses env.seed)
    if experts:
        changes["experts"] = {**base["experts"], **experts}
    return merge(from_dict(DistillConfig, base), changes)


def train(cfg: DistillConfig, run: Path, threads: int) -> dict:
    """Train ``cfg`` in ``run``, or resume it there (on ``threads``) where it stopped."""
    if (run / "checkpoints" / "last.pt").exists():
        threads_now = [f"threads={threads}", f"env.sim.nthread={threads}"]
        return DistillTrainer(None, run, resume=True, overrides=threads_now).train()
    return DistillTrainer(cfg, run, show_progress=True).train()
