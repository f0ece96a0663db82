"""The paper's whole chain from one command, and its Table 1.

stage 1 experts (reused where a checkpoint exists) -> stage 2 distillation variants (one per
DAgger ratio) -> stage 3 PPO fine-tune of each -> the direct-PPO baseline; every policy is
evaluated by the shared evaluator and the results are written as ``table1.md`` / ``table1.csv``
with per-clip breakdowns, plus success-vs-epoch plots. ``seeds > 1`` repeats every training and
reports mean and standard deviation.
"""

from __future__ import annotations

import csv
import hashlib
import json
import multiprocessing
import os
import shutil
import statistics
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from polymimic.configs import Config, apply_overrides, from_dict, merge, param, to_dict
from polymimic.dataset import (
    PAPER_CLIPS,
    SHIPPED_EXPERTS,
    expand_clips,
    resolve_checkpoint,
    resolve_clip,
)
from polymimic.errors import UserError
from polymimic.eval.core import PerturbedEvalConfig
from polymimic.eval.evaluate import evaluate_checkpoint
from polymimic.learn.config import DISTILL_PRESETS, TRAIN_PRESETS, DistillConfig, TrainConfig
from polymimic.learn.distill import MIRRORED, DistillTrainer
from polymimic.learn.train import PPOTrainer
from polymimic.motion.clip import load_clip, save_clip
from polymimic.motion.mirror import mirror_clip
from polymimic.policy.checkpoint import slim_checkpoint
from polymimic.policy.loader import load_policy
from polymimic.policy.networks import PolicyConfig
from polymimic.utils import atomic_write

PAPER_RATIOS = (0.0, 0.25, 0.75)  # BC only; 75% BC + 25% DAgger; 25% BC + 75% DAgger


def variant_name(ratio: float) -> str:
    if ratio == 0.0:
        return "BC w/o DAgger"
    return f"BC {round(100 * (1 - ratio))}%, DAgger {round(100 * ratio)}%"


@dataclass
class PipelinePreset(Config):
    """The chain's trainings as config values; each job takes its clips and seed from here.

    The fine-tunes and the baseline train in the students' environment with their network
    (set in each preset), so that every row of Table 1 is the same policy class.
    """

    clips: tuple[str, ...] = param(PAPER_CLIPS, "the clips of Table 1 (or a group of them)")
    held_out: tuple[str, ...] = param(
        (), "clips no training sees: every unified policy is also evaluated on them, zero-shot"
    )
    dagger_ratios: tuple[float, ...] = param(
        PAPER_RATIOS, "one distillation, and its fine-tune, per DAgger ratio"
    )
    eval_trials: int = param(
        0, "Table 1's perturbed trials per clip (0: the paper's nominal rollout only)", ge=0
    )
    expert: TrainConfig = param(factory=TrainConfig)
    expert_init: str = param(
        "", "the checkpoint or released model each missing expert starts from ('': random)"
    )
    distill: DistillConfig = param(factory=DistillConfig)
    finetune: TrainConfig = param(factory=TrainConfig)
    baseline: bool = param(True, "train the direct-PPO baseline row(s)")
    scratch: TrainConfig = param(factory=TrainConfig)
    # issue 14's augmentation: the mirror of a valid clip is a valid clip, and the mirror of its
    # expert tracks it (policy/mirrored.py), so the mirrored half of the data costs no training
    mirror: bool = param(
        False,
        "stages 2-3 also train on the left-right mirror of every training clip, each taught by "
        "the mirror of its clip's expert; Table 1 still evaluates the clips themselves",
    )
    long_scratch_samples: int = param(
        0,
        "a second baseline row, seed 0 only: the scratch run trained on to this many samples "
        "(0: none; it continues seed 0's run), to see whether direct PPO gets there at all",
        ge=0,
    )

    def check(self) -> None:
        self.clips = expand_clips(self.clips)  # a group of the dataset spec -> its clips
        self.held_out = expand_clips(self.held_out) if self.held_out else ()
        if both := sorted(set(self.clips) & set(self.held_out)):
            raise UserError(f"held_out clips are also training clips: {', '.join(both)}")
        for r in self.dagger_ratios:
            if not 0.0 <= r <= 1.0:
                raise UserError(f"DAgger ratio must be in [0, 1], got {r}")
        if not self.dagger_ratios:
            raise UserError("dagger_ratios: at least one ratio")


def _pipeline_preset(clips, expert, distill, ppo, finetune: dict, scratch: dict) -> PipelinePreset:
    students = {"env": distill.env, "policy": distill.policy}
    return PipelinePreset(
        clips=clips,
        expert=expert,
        distill=distill,
        finetune=merge(ppo, {**students, "freeze_actor_normalizer": True, **finetune}),
        scratch=merge(ppo, {**students, **scratch}),
    )


# the training perturbations of the robust recipe: the evaluator's (eval.core.EVAL_PERTURBATION)
# with 1.5x its height error and 1.6x its start-state noise, no pushes; and the trainers'
# periodic evaluation perturbed too, so that the best checkpoint is the most robust one
ROBUST_TRAIN_PERTURBATION = {
    "yaw_deg": 180.0,
    "xy_offset_m": 1.0,
    "height_offset_m": 0.015,
    "joint_noise_rad": 0.08,
    "joint_vel_noise": 0.8,
}
_ROBUST = {"env": {"perturb": ROBUST_TRAIN_PERTURBATION}, "eval_trials": 16}

PIPELINE_PRESETS: dict[str, PipelinePreset] = {
    "smoke": _pipeline_preset(
        ("walk", "swing"),
        expert=TRAIN_PRESETS["tiny"],
        distill=DISTILL_PRESETS["smoke"],
        ppo=TRAIN_PRESETS["tiny"],
        finetune={},
        scratch={},
    ),
    "cpu": _pipeline_preset(
        PAPER_CLIPS,
        expert=TRAIN_PRESETS["cpu"],
        # budgets sized for two jobs side by side on a 2-core machine (--jobs 2): 18 min per
        # distillation and per fine-tune; the baseline gets about the env samples of the whole
        # chain it competes with (six experts 6.7 M + distillation ~2 M + fine-tune ~2 M)
        distill=merge(
            DISTILL_PRESETS["cpu"],
            {"max_minutes": 18.0, "warmup_iterations": 40, "lr_final_frac": 0.1},
        ),
        ppo=merge(TRAIN_PRESETS["cpu"], {"max_samples": 0, "stop_on_success": False}),
        finetune={
            "max_minutes": 18.0,
            # a fitted actor waits for a fitted critic, and takes the anchors' (PM2) small steps
            "ppo": {"critic_warmup_iterations": 50, "actor_lr": 2e-5},
        },
        scratch={"max_minutes": 0, "max_samples": 11_000_000},
    ),
    # the robust recipe (issue 13): every stage trains on perturbed episodes (the evaluator's
    # perturbations, a little larger), the students learn recoveries from noisy DAgger rollouts,
    # and every evaluation (model selection, Table 1) is the perturbed one
    "robust": PipelinePreset(
        clips=PAPER_CLIPS,
        eval_trials=16,
        expert=merge(TRAIN_PRESETS["cpu"], {**_ROBUST, "eval_every": 10}),
        distill=merge(
            DISTILL_PRESETS["cpu"],
            {
                **_ROBUST,
                "max_minutes": 18.0,
                "warmup_iterations": 40,
                "lr_final_frac": 0.1,
                "action_noise": 0.1,
            },
        ),
        finetune=merge(
            TRAIN_PRESETS["cpu"],
            {
                **_ROBUST,
                "max_samples": 0,
                "stop_on_success": False,
                "max_minutes": 18.0,
                "freeze_actor_normalizer": True,
                "ppo": {"critic_warmup_iterations": 50, "actor_lr": 2e-5, "anchor_kl_coef": 1.0},
            },
        ),
        # the baseline gets the env samples of the whole chain (experts ~6.7 M before their
        # robust retraining, distillation ~1.8 M, fine-tune ~1.7 M), its second row three times
        scratch=merge(
            TRAIN_PRESETS["cpu"],
            {**_ROBUST, "max_minutes": 0, "max_samples": 11_000_000, "stop_on_success": False},
        ),
        long_scratch_samples=33_000_000,
    ),
    "paper": _pipeline_preset(
        PAPER_CLIPS,
        expert=TRAIN_PRESETS["paper"],
        distill=DISTILL_PRESETS["paper"],
        ppo=TRAIN_PRESETS["paper"],
        finetune={"ppo": {"critic_warmup_iterations": 20}},
        scratch={},
    ),
}

# issue 14: the robust recipe on all 31 shipped ACCAD takes. Each missing expert is warm-started
# from the shipped robust unified policy (its observation normaliser frozen, a fresh critic fitted
# alone first, as the robust experts were from theirs) and stops once it tracks under
# perturbation; one distillation (75 % BC, 25 % DAgger: the best variant of Table 1) and its
# fine-tune, with budgets scaled for the larger clip set; no baseline. The students have the
# paper's 1024-512 network (PolicyConfig's default): at equal samples it tracks the 31 takes
# under perturbation better than the 512-256 one of the six-clip presets
# (results/accad31/stage2_student_size/), and the budgets are in samples, so that a row does not
# depend on the machine's speed. The students clip actions at 2, not 1: four released experts
# (run, cartwheel, walk_leap_walk, run_to_stand) track only with that reach, from a continuation
# at a 0.5 m training termination (results/expert_ab_run_reach.md), and a student must be able
# to output what its experts do (ExpertBank.check_env).
_PAPER_NETWORK = {k: getattr(PolicyConfig(), k) for k in ("actor_hidden", "critic_hidden")}
_STUDENT_ENV = {"action_clip": 2.0}
_ACCAD31 = {
    "clips": ("accad31",),
    "dagger_ratios": (0.25,),
    "expert": {
        "max_minutes": 20.0,
        "freeze_actor_normalizer": True,
        "ppo": {"critic_warmup_iterations": 20},
    },
    "expert_init": "robust_stage3_bc75_dagger25_ppo_seed0",
    "distill": {  # 7.0 M samples
        "max_minutes": 0.0,
        "max_iterations": 854,
        "policy": _PAPER_NETWORK,
        "env": _STUDENT_ENV,
    },
    "finetune": {
        "max_minutes": 0.0,
        "max_samples": 1_200_000,
        "policy": _PAPER_NETWORK,
        "env": _STUDENT_ENV,
    },
    "scratch": {"policy": _PAPER_NETWORK},  # unused (no baseline), but the same policy class
    "baseline": False,
}
PIPELINE_PRESETS["accad31"] = merge(PIPELINE_PRESETS["robust"], _ACCAD31)
# the leave-out test: the same on the training split, the held-out takes evaluated zero-shot
PIPELINE_PRESETS["accad31_leave_out"] = merge(
    PIPELINE_PRESETS["accad31"], {"clips": ("accad31_train",), "held_out": ("accad31_held_out",)}
)
# issue 14, wider: all 81 Female1 takes (data/accad_female1_all: the shipped 31 and the other 50;
# run with POLYMIMIC_DATA=data/accad_female1_all). The 31 experts are accad31's
# (--experts-dir results/accad31/experts); each missing one is warm-started from the released
# accad31 policy, which tracks more of the new takes than the Table 1 policy (6 of 50 against 4
# of 24 of them: results/accad31/unseen_takes.md), so it has that policy's network and its
# action reach, and it trains until it tracks 32 of 32 perturbed trials (not 16: an accad31
# expert that stopped at 16 of 16 passed 25 of 32 unseen ones, experts_unseen_trial_seeds.md)
# or 2 M samples; its update in bf16 where the CPU has bf16 instructions (1.4-1.7x the samples
# per second there at 7-31 % more samples to the walk expert's goal: results/bf16_update_ab.md;
# fp32 elsewhere). The distillation's budget grows with the clips: 15 M samples. An evaluation
# of 81 clips (up to 51 s long) at 16 trials takes about 3 minutes on the 2 cores, so the
# training-time ones (model selection, trial seed 0) are rarer and at 8 trials.
# The experts' training episodes end at 0.5 m of per-body error, not 0.25: stand_to_run_backwards,
# which reached 9 of 32 unseen trials in 2 M samples at 0.25, tracked 32 of 32 after 0.41 M more
# at 0.5 (16 of 16 unseen; results/accad81/expert_ab_term05.md). 22 released experts of this
# preset, which reached their goal at 0.25, were trained so (their config.json says it).
_ACCAD81 = {
    "clips": ("accad81",),
    "expert_init": "accad31",
    "expert": {
        "max_minutes": 0.0,
        "max_samples": 2_000_000,
        "eval_trials": 32,
        "policy": _PAPER_NETWORK,
        "env": {**_STUDENT_ENV, "termination_threshold": 0.5},
        "ppo": {"bf16": None},
    },
    # 15.0 M samples; the student's fit in bf16 where the CPU has it (3.3x faster, the same
    # held-out fit: results/bf16_distill_fit.md)
    "distill": {"max_iterations": 1831, "eval_every": 100, "eval_trials": 8, "bf16": None},
    "finetune": {"max_samples": 2_000_000, "eval_every": 40, "eval_trials": 8},
}
PIPELINE_PRESETS["accad81"] = merge(PIPELINE_PRESETS["accad31"], _ACCAD81)
PIPELINE_PRESETS["accad81_leave_out"] = merge(
    PIPELINE_PRESETS["accad81"], {"clips": ("accad81_train",), "held_out": ("accad31_held_out",)}
)


def variant_slug(ratio: float) -> str:
    if ratio == 0.0:
        return "bc"
    return f"bc{round(100 * (1 - ratio))}_dagger{round(100 * ratio)}"


def release_paths(out_dir: Path, slug: str, kind: str) -> tuple[Path, Path]:
    """Where a run's release copy and its logs go: ``experts/<clip>.pt`` and ``experts/<clip>/``
    for an expert (the shipped experts' layout, so that ``--experts-dir`` takes the folder),
    ``checkpoints/<slug>.pt`` and ``runs/<slug>/`` for a unified policy."""
    if kind == "expert":
        return out_dir / "experts" / f"{slug}.pt", out_dir / "experts" / slug
    return out_dir / "checkpoints" / f"{slug}.pt", out_dir / "runs" / slug


def release_run(run: Path, out_dir: Path, slug: str, kind: str = "unified") -> Path:
    """A run's best policy as a small checkpoint and its logs beside it (``release_paths``):
    what Table 1 is evaluated from and its plots are drawn from."""

    ckpt, logs = release_paths(out_dir, slug, kind)
    ckpt = slim_checkpoint(run / "checkpoints" / "best.pt", ckpt)
    logs.mkdir(parents=True, exist_ok=True)
    for name in ("metrics.csv", "summary.json", "config.json", "eval_best.json", INPUTS_FILE):
        if (run / name).is_file():
            shutil.copyfile(run / name, logs / name)
    return ckpt


ROW_FILE = "table1_row.json"  # a released run's Table 1 row, beside its logs


def released_row(job: Job, out_dir: Path, slug: str, eval_trials: int) -> dict | None:
    """The Table 1 row of a run released into ``out_dir`` by an earlier invocation, if it was
    made with the job's configuration and evaluated with the same number of trials: so that a
    pipeline resumes from its committed outputs alone (the runs folder may be gone)."""
    ckpt, logs = release_paths(out_dir, slug, job.kind)
    if not all(p.is_file() for p in (logs / ROW_FILE, logs / "config.json", ckpt)):
        return None
    stored = to_dict(from_dict(type(job.cfg), json.loads((logs / "config.json").read_text())))
    if _comparable(stored) != _comparable(to_dict(job.cfg)):
        raise UserError(
            f"{logs}: this released run was made with a different configuration; remove it "
            "(and its checkpoint) or choose another --out folder"
        )
    check_inputs(logs, job)
    row = json.loads((logs / ROW_FILE).read_text())
    return row if row.get("eval_trials", 0) == eval_trials else None


INPUTS_FILE = "inputs.json"  # beside a run's config.json: the contents of the files it names


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def job_inputs(job: Job) -> dict:
    """What a job's configuration names by path, by content: the sha256 of each expert file of
    a distillation, or of the distillation a fine-tune continues (an expert released again
    under the same path is another input, which the configuration alone cannot tell)."""
    experts = job.cfg.experts if job.kind == "distill" else job.teacher_experts
    digests = {}
    for clip, ref in (experts or {}).items():
        path = Path(ref.removeprefix(MIRRORED))
        if path.is_file():
            digests[clip] = _sha256(path)
    return {"experts": digests} if digests else {}


def check_inputs(folder: Path, job: Job) -> None:
    """Refuse a run or release in ``folder`` whose recorded inputs (INPUTS_FILE, if it has one)
    differ from the files the job's configuration names now."""
    if not (folder / INPUTS_FILE).is_file():
        return  # written before inputs were recorded: the configuration check alone
    stored = json.loads((folder / INPUTS_FILE).read_text()).get("experts", {})
    now = job_inputs(job).get("experts", {})
    changed = sorted(c for c in stored.keys() & now.keys() if stored[c] != now[c])
    if changed:
        raise UserError(
            f"{folder}: made from other expert files than those of {', '.join(changed)} now "
            "(released again since); remove it (and what was trained from it) or choose "
            "another folder"
        )


def _expert_path(experts_dir: Path, clip: str) -> Path | None:
    for p in (experts_dir / f"{clip}.pt", experts_dir / clip / "checkpoints" / "best.pt"):
        if p.is_file():
            return p
    return None


def _outside_expert_row(path: Path, clip: str, runs_dir: Path, eval_trials: int, perturbed) -> dict:
    """The Table 1 row of an expert this pipeline did not train, evaluated once per file:
    kept in ``runs_dir/expert_rows/`` under the file's sha256, so that a resumed pipeline does
    not evaluate every expert again (and a file released again under the same path is)."""
    cache = runs_dir / "expert_rows" / f"{clip}.json"
    digest = _sha256(path)
    if cache.is_file():
        stored = json.loads(cache.read_text())
        if (stored.get("sha256"), stored.get("eval_trials")) == (digest, eval_trials):
            return stored["row"]
    results = evaluate_checkpoint(path, clips=[clip], perturbed=perturbed)
    row = {**_eval_row(results), "samples": results["samples"], "seed": 0}
    row["best_iteration"] = results["iteration"]
    cache.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"sha256": digest, "eval_trials": eval_trials, "row": row})
    cache.write_text(text)
    return json.loads(text)["row"]  # as a resume reads it back (tuples become lists)


def _display_path(path) -> str:
    """A path as Table 1 prints it: relative to the working directory when inside it."""
    p = Path(str(path))
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve())) if str(path) else ""
    except ValueError:
        return str(path)


def _eval_row(results: dict) -> dict:
    row = {
        "checkpoint": _display_path(results.get("checkpoint", "")),
        "success": results["success"],
        "gt_err": results["gt_err"],
        "clips": {k: (v["success"], v["gt_err"]) for k, v in results["clips"].items()},
    }
    if "robust_success" in results:
        row["robust_success"] = results["robust_success"]
        row["clips_robust"] = {k: v["robust_success"] for k, v in results["clips"].items()}
    return row


# where the package keeps its released experts, as a path's last parts: polymimic/models/experts
_SHIPPED_EXPERT_PARTS = SHIPPED_EXPERTS.parts[-3:]


def _shipped_expert_ref(path: str) -> str:
    """An expert path as a configuration means it: a checkpoint shipped in the package is the
    same expert whichever checkout or environment it was installed in (a run's config.json
    stores the path as it was, absolute where the package lay outside the working directory);
    any other path stays as written."""
    prefix = MIRRORED if path.startswith(MIRRORED) else ""
    parts = Path(path[len(prefix) :]).parts
    n = len(_SHIPPED_EXPERT_PARTS)
    if len(parts) > n and parts[-n - 1 : -1] == _SHIPPED_EXPERT_PARTS:
        return f"{prefix}<shipped>/{parts[-1]}"
    return path


def _comparable(d):
    """A config as JSON data without the thread counts (they may differ between invocations)
    and with the shipped experts' paths made independent of where the package is installed."""
    if isinstance(d, dict):
        out = {k: _comparable(v) for k, v in d.items() if k not in ("threads", "nthread")}
        if isinstance(d.get("experts"), dict):
            out["experts"] = {c: _shipped_expert_ref(p) for c, p in d["experts"].items()}
        return {k: v for k, v in out.items() if v != {}}
    if isinstance(d, list | tuple):
        return [_comparable(v) for v in d]
    return d


def run_status(run: Path, cfg) -> str:
    """'new', 'partial' (resume from last.pt) or 'done' (summary.json); a run folder holding a
    different configuration is an error, not silently reused."""
    if (run / "config.json").is_file():
        # resolved through the config class, so an older partial config.json compares too
        stored = to_dict(from_dict(type(cfg), json.loads((run / "config.json").read_text())))
        wanted = to_dict(cfg)
        if _comparable(stored) != _comparable(wanted):
            raise UserError(
                f"{run}: this run folder was made with a different configuration; "
                "remove it or choose another --runs folder"
            )
    if (run / "summary.json").is_file():
        return "done"
    if (run / "checkpoints" / "last.pt").is_file():
        return "partial"
    return "new"


@dataclass
class Job:
    """One training of the pipeline: a distillation, a fine-tune or the scratch baseline."""

    name: str
    kind: str  # "expert" | "distill" | "finetune" | "scratch"
    cfg: object  # DistillConfig or TrainConfig
    run: Path
    init: Path | None = None  # finetune: the student checkpoint; expert: its warm start
    after: tuple[str, ...] = ()  # the jobs that must finish first
    # a finished run of the same configuration but a smaller max_samples: this run copies it
    # and trains on to its own budget (the long baseline continues the seed-0 one)
    continues: Path | None = None
    # a fine-tune: the experts of the distillation it continues (for job_inputs)
    teacher_experts: dict[str, str] | None = None


def _apply_threads(job: Job, threads: int) -> None:
    if not threads:
        return
    job.cfg = merge(job.cfg, {"threads": threads, "env": {"sim": {"nthread": threads}}})


def run_job(job: Job, threads: int = 0, show_progress: bool = False) -> dict:
    """Train one job, resuming a partial run and skipping a finished one (a worker entry)."""
    _apply_threads(job, threads)
    status = run_status(job.run, job.cfg)
    if status != "new":
        check_inputs(job.run, job)
    if status == "done":
        return _finished(job, json.loads((job.run / "summary.json").read_text()))
    overrides = []
    if status == "new" and job.continues is not None and _continue_from(job):
        status, overrides = "partial", [f"max_samples={job.cfg.max_samples}"]
    resume = status == "partial"
    if resume and threads:  # this invocation's cores, not the interrupted one's
        overrides += [f"threads={threads}", f"env.sim.nthread={threads}"]
    if job.kind == "distill":
        trainer = DistillTrainer(
            None if resume else job.cfg,
            job.run,
            show_progress=show_progress,
            resume=resume,
            overrides=overrides,
        )
    else:
        trainer = PPOTrainer(
            None if resume else job.cfg,
            job.run,
            resume=resume,
            init_checkpoint=None if resume else job.init,
            kind=job.kind,
            show_progress=show_progress,
            overrides=overrides,
        )
    if not resume and (inputs := job_inputs(job)):
        (job.run / INPUTS_FILE).write_text(json.dumps(inputs, indent=1))
    return _finished(job, trainer.train())


def _continue_from(job: Job) -> bool:
    """Make ``job.run`` a copy of the finished run ``job.continues`` (summary.json left out, so
    that it resumes from its last.pt): the samples they share are trained once. False, with a
    line why, where that run is not on this machine (a released row keeps no last.pt), did not
    end at its sample budget or was made with another configuration; the job then trains from
    the start."""
    src = job.continues
    if not ((src / "summary.json").is_file() and (src / "checkpoints" / "last.pt").is_file()):
        print(f"[pipeline] {job.name}: no finished {src} here; training from the start")
        return False
    if json.loads((src / "summary.json").read_text()).get("stop_reason") != "max_samples":
        print(f"[pipeline] {job.name}: {src} did not stop at its sample budget; from the start")
        return False
    stored = to_dict(from_dict(type(job.cfg), json.loads((src / "config.json").read_text())))
    wanted = to_dict(merge(job.cfg, {"max_samples": stored["max_samples"]}))
    if _comparable(stored) != _comparable(wanted):
        print(f"[pipeline] {job.name}: {src} has another configuration; training from the start")
        return False
    shutil.copytree(src, job.run, ignore=shutil.ignore_patterns("summary.json"))
    print(f"[pipeline] {job.name}: continues {src} ({stored['max_samples']} samples)")
    return True


def _finished(job: Job, summary: dict) -> dict:
    """A run's summary; a diverged run stops the pipeline (its rows would be no result)."""
    if summary.get("stop_reason") == "diverged":
        raise UserError(
            f"{job.run}: {job.name} diverged (checkpoints/last.pt, iteration "
            f"{summary.get('checkpoint_iteration')}, is its last good state); lower its "
            "learning rate (--set) or remove the folder to train it again"
        )
    return summary


def plan_jobs(
    pp: PipelinePreset,
    expert_paths: dict[str, Path],
    runs_dir: Path,
    seeds: int,
    expert_jobs: tuple[Job, ...] = (),
    mirrored: dict[str, str] | None = None,
    workers: int = 1,
) -> list[Job]:
    """The trainings in the order they start: the missing experts, every seed's chain (its
    distillations after the experts, its fine-tunes after their distillations), then the
    baselines: seed 0's, the long one (which continues seed 0's run), the other seeds'.

    With ``workers`` > 1 the baselines go first: they are the longest paths of the plan (seed
    0's and the long one in sequence, 33 M samples on one lane for the robust preset), and
    started last they leave the other lanes idle at the end. benchmarks/pipeline_wall.py
    (:func:`simulated_wall` with durations measured on the 2-core machine): 8.8 h for the
    robust preset's three seeds with the chain first, 7.9 h with the baselines first; the
    chain's rows then land from about 4 h on instead of from 18 min."""
    jobs: list[Job] = list(expert_jobs)
    experts_done = tuple(j.name for j in expert_jobs)
    # as Table 1 prints them, so that a run's config does not name the checkout's location
    experts = {c: _display_path(p) for c, p in expert_paths.items()}
    # mirrored clip file -> the clip it mirrors: trained beside the clips, by mirrored experts
    mirrored = mirrored or {}
    experts |= {m: MIRRORED + experts[source] for m, source in mirrored.items()}
    clips = (*pp.clips, *mirrored)
    for seed in range(seeds):
        tag = f"seed{seed}"
        distill_jobs = [
            Job(
                f"distill_r{ratio:g} {tag}",
                "distill",
                merge(
                    pp.distill,
                    {"clips": clips, "experts": experts, "dagger_ratio": ratio, "seed": seed},
                ),
                runs_dir / tag / f"distill_r{ratio:g}",
                after=experts_done,
            )
            for ratio in pp.dagger_ratios
        ]
        jobs += distill_jobs
        for ratio, dj in zip(pp.dagger_ratios, distill_jobs, strict=True):
            jobs.append(
                Job(
                    f"finetune_r{ratio:g} {tag}",
                    "finetune",
                    merge(pp.finetune, {"clips": clips, "seed": seed}),
                    runs_dir / tag / f"finetune_r{ratio:g}",
                    init=dj.run / "checkpoints" / "best.pt",
                    after=(dj.name,),
                    teacher_experts=dj.cfg.experts,
                )
            )
    if not pp.baseline:
        return jobs
    scratch_jobs = [
        Job(
            f"scratch seed{seed}",
            "scratch",
            merge(pp.scratch, {"clips": pp.clips, "seed": seed}),
            runs_dir / f"seed{seed}" / "scratch",
        )
        for seed in range(seeds)
    ]
    if pp.long_scratch_samples:
        # the same run as seed 0's baseline, trained on: its first samples are seed 0's row,
        # bit for bit (no schedule depends on the budget), so it continues that run
        first = scratch_jobs[0]
        long = merge(first.cfg, {"max_samples": pp.long_scratch_samples})
        run = runs_dir / "seed0" / "scratch_long"
        shorter = 0 < first.cfg.max_samples < pp.long_scratch_samples
        continues = first.run if shorter else None
        after = (first.name,) if continues else ()
        scratch_jobs.insert(
            1, Job("scratch_long seed0", "scratch", long, run, after=after, continues=continues)
        )
    return scratch_jobs + jobs if workers > 1 else jobs + scratch_jobs


def ready_jobs(pending: list[Job], finished: set[str]) -> list[Job]:
    """The pending jobs whose prerequisites have finished, in plan order (the order they
    start in)."""
    return [j for j in pending if all(a in finished for a in j.after)]


def simulated_wall(jobs: list[Job], seconds: dict[str, float], workers: int) -> float:
    """Wall seconds of :func:`_run_jobs`'s schedule when job ``name`` takes ``seconds[name]``
    (evaluations between jobs and thread counts left out): for estimates of a whole plan
    from measured job durations."""
    t, pending, finished, ends = 0.0, list(jobs), set(), {}
    while pending or ends:
        for job in ready_jobs(pending, finished)[: workers - len(ends)]:
            pending.remove(job)
            ends[job.name] = t + seconds[job.name]
        if not ends:
            raise ValueError(f"jobs wait for jobs that are not in the plan: {pending}")
        name = min(ends, key=ends.get)
        t = ends.pop(name)
        finished.add(name)
    return t


def write_mirrored_clips(clips: tuple[str, ...], folder: Path) -> dict[str, str]:
    """The left-right mirror of each clip as ``folder/<clip>_mirrored.npz`` (written once; the
    mirror is deterministic): mirrored clip file -> the clip it mirrors."""
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for clip in clips:
        path = folder / f"{Path(clip).stem}_mirrored.npz"
        if not path.is_file():
            save_clip(mirror_clip(load_clip(resolve_clip(clip))), path)
        out[str(path)] = clip
    return out


def _auto_threads(cores: int, workers: int, ready: int, running: int) -> int:
    """Threads for a job about to start. A job that is the only one ready while none runs is
    one every pending job waits for (a distillation after its experts, a fine-tune after its
    distillation): it gets every core, which would otherwise idle while it trains."""
    if ready == 1 and running == 0:
        return cores
    return max(1, cores // workers)


def _run_jobs(
    jobs: list[Job], workers: int, show_progress: bool, threads: int = 0, on_done=None
) -> None:
    """Run jobs in dependency order, ``workers`` at a time in separate processes (each with
    ``threads`` threads, default cpu_count // workers, or every core for a job that starts
    alone while all the others wait for it) or, with one worker, here with progress bars
    (``threads`` 0: torch's and MuJoCo's defaults). ``on_done(job)`` runs here after each job
    has finished (Table 1's rows land as their trainings do)."""
    on_done = on_done or (lambda job: None)
    if workers <= 1:
        for job in jobs:
            print(f"[pipeline] {job.name}: {job.run}", flush=True)
            run_job(job, threads, show_progress=show_progress)
            on_done(job)
        return

    cores = os.cpu_count() or 1
    pending, running, finished = list(jobs), {}, set()
    t0 = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        while pending or running:
            ready = ready_jobs(pending, finished)
            for job in ready:
                if len(running) >= workers:
                    break
                pending.remove(job)
                job_threads = threads or _auto_threads(cores, workers, len(ready), len(running))
                running[pool.submit(run_job, job, job_threads)] = job
                print(
                    f"[pipeline {time.perf_counter() - t0:6.0f} s] start {job.name} "
                    f"({job_threads} thread(s)): {job.run}",
                    flush=True,
                )
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                job = running.pop(fut)
                summary = fut.result()  # a failed job stops the pipeline with its error
                finished.add(job.name)
                on_done(job)
                best = summary.get("best") or {}
                print(
                    f"[pipeline {time.perf_counter() - t0:6.0f} s] done {job.name}: "
                    f"{summary.get('stop_reason')}, {summary.get('samples')} samples, best "
                    f"success {best.get('success')} gt_err {best.get('gt_err')}",
                    flush=True,
                )


def run_pipeline(
    preset: str = "robust",
    out_dir: str | Path = "results",
    runs_dir: str | Path = "runs/pipeline",
    experts_dir: str | Path | tuple = SHIPPED_EXPERTS,
    dagger_ratios: tuple[float, ...] | None = None,
    seeds: int = 1,
    show_progress: bool = True,
    jobs: int = 1,
    threads: int = 0,
    overrides: list[str] | None = None,
) -> dict:
    """The whole chain. Runs that finished are reused and partial ones resumed, so an
    interrupted pipeline continues where it stopped; ``jobs`` trains that many at once.
    ``experts_dir``: one folder or several, searched in order (then ``out_dir/experts``) for
    ``<clip>.pt``; a clip without one gets its expert trained. ``dagger_ratios`` replaces the
    preset's. ``overrides``: ``FIELD=VALUE`` of the preset's :class:`PipelinePreset`, e.g.
    ``distill.lr=1e-4`` or ``finetune.ppo.actor_lr=1e-5``."""

    if preset not in PIPELINE_PRESETS:
        raise UserError(
            f"unknown pipeline preset '{preset}' (choose from {list(PIPELINE_PRESETS)})"
        )
    if seeds < 1:
        raise UserError(f"--seeds must be >= 1, got {seeds}")
    if jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {jobs}")
    pp = PIPELINE_PRESETS[preset]
    if dagger_ratios is not None:
        pp = merge(pp, {"dagger_ratios": tuple(dagger_ratios)})
    pp = apply_overrides(pp, overrides)
    out_dir, runs_dir = Path(out_dir), Path(runs_dir)
    search = [
        Path(d) for d in (experts_dir if isinstance(experts_dir, tuple | list) else [experts_dir])
    ]
    search.append(out_dir / "experts")  # the experts this pipeline trained and released
    t_start = time.perf_counter()
    perturbed = PerturbedEvalConfig(trials=pp.eval_trials) if pp.eval_trials else None
    rows: dict[str, list[dict]] = {}
    curves: dict[str, dict[str, Path]] = {}

    def evaluate_row(ckpt: Path) -> dict:
        row = _eval_row(evaluate_checkpoint(ckpt, clips=list(pp.clips), perturbed=perturbed))
        if pp.held_out:  # zero-shot: clips no training of the chain has seen
            row["held_out"] = _eval_row(
                evaluate_checkpoint(ckpt, clips=list(pp.held_out), perturbed=perturbed)
            )
        return row

    # Stage 1: the experts that exist are evaluated, the missing ones become jobs
    expert_paths: dict[str, Path] = {}
    expert_jobs: list[Job] = []
    init = None
    for clip in pp.clips:
        path = next((p for d in search if (p := _expert_path(d, clip)) is not None), None)
        if path is None:
            if pp.expert_init and init is None:
                init = resolve_checkpoint(pp.expert_init)
                load_policy(init)  # a bad warm start fails here, not in every job
            cfg = merge(pp.expert, {"clips": (clip,)})
            expert_jobs.append(
                Job(f"expert {clip}", "expert", cfg, runs_dir / "experts" / clip, init)
            )
            path = release_paths(out_dir, clip, "expert")[0]  # its release copy, once trained
        else:  # a released expert of this pipeline keeps its row; any other is evaluated
            saved = path.parent / path.stem / ROW_FILE
            row = json.loads(saved.read_text()) if saved.is_file() else None
            if row is None or row.get("eval_trials", 0) != pp.eval_trials:
                row = _outside_expert_row(path, clip, runs_dir, pp.eval_trials, perturbed)
            rows.setdefault(f"Stage 1: Expert {clip}", []).append(row)
        expert_paths[clip] = path

    # Stages 2 and 3 and the baseline; each row lands in Table 1 as soon as its training ends
    mirrored = write_mirrored_clips(pp.clips, runs_dir / "mirrored_clips") if pp.mirror else {}
    planned = plan_jobs(
        pp, expert_paths, runs_dir, seeds, tuple(expert_jobs), mirrored, workers=jobs
    )
    outputs = {}  # job name -> (row name, release slug, plot, curve label)
    for job in expert_jobs:
        clip = job.cfg.clips[0]
        outputs[job.name] = (f"Stage 1: Expert {clip}", clip, "", "")
    for seed in range(seeds):
        tag = f"seed{seed}"
        for ratio in pp.dagger_ratios:
            name, slug = variant_name(ratio), variant_slug(ratio)
            outputs[f"distill_r{ratio:g} {tag}"] = (
                f"Stage 2: {name}",
                f"stage2_{slug}_{tag}",
                "stage2",
                f"{name} ({tag})",
            )
            outputs[f"finetune_r{ratio:g} {tag}"] = (
                f"Stage 3: {name} + PPO", f"stage3_{slug}_ppo_{tag}", "stage3",
                f"{name} + PPO ({tag})",
            )  # fmt: skip
        outputs[f"scratch {tag}"] = (
            "Baseline: Direct PPO w/o BC", f"baseline_direct_ppo_{tag}", "stage3",
            f"Direct PPO ({tag})",
        )  # fmt: skip
    if pp.long_scratch_samples:
        outputs["scratch_long seed0"] = (
            f"Baseline: Direct PPO w/o BC, {pp.long_scratch_samples / 1e6:g} M samples",
            "baseline_direct_ppo_long_seed0", "stage3",
            f"Direct PPO, {pp.long_scratch_samples / 1e6:g} M samples (seed0)",
        )  # fmt: skip
    row_order = [f"Stage 1: Expert {c}" for c in pp.clips]
    names = list(dict.fromkeys(o[0] for o in outputs.values() if not o[0].startswith("Stage 1")))
    row_order += sorted(names, key=lambda n: ("Stage 2" not in n, "Stage 3" not in n))
    finished: list[dict] = []  # the rows of the trainings that have finished

    def info_now() -> dict:
        return {
            "preset": preset,
            "clips": list(pp.clips),
            "held_out": list(pp.held_out),
            "seeds": seeds,
            "dagger_ratios": list(pp.dagger_ratios),
            "jobs": jobs,
            "eval_trials": pp.eval_trials,
            "wall_s": round(time.perf_counter() - t_start, 1),
            "train_wall_s": round(sum(r.get("train_wall_s") or 0 for r in finished), 1),
            "finished_trainings": len(finished),
            "planned_trainings": len(planned),
        }

    def ordered_rows() -> dict[str, list[dict]]:
        return {k: sorted(rows[k], key=lambda r: r["seed"]) for k in row_order if k in rows}

    def add_row(job: Job, row: dict | None = None) -> None:
        row_name, slug, curve, label = outputs[job.name]
        if row is None:  # a training that finished now: release it, evaluate the release copy
            ckpt = release_run(job.run, out_dir, slug, job.kind)
            if job.kind == "expert":
                row = _eval_row(evaluate_checkpoint(ckpt, clips=[slug], perturbed=perturbed))
            else:
                row = evaluate_row(ckpt)
            summary = json.loads((job.run / "summary.json").read_text())
            row.update(
                seed=job.cfg.seed,
                samples=summary.get("samples"),
                train_wall_s=summary.get("wall_s"),
                best_iteration=(summary.get("best") or {}).get("iteration"),
                eval_trials=pp.eval_trials,
            )
            if job.kind == "finetune":  # stage 3 must help at the end of its budget, too
                end = slim_checkpoint(
                    job.run / "checkpoints" / "last.pt", ckpt.with_name(f"{slug}_end.pt")
                )
                last = evaluate_checkpoint(end, clips=list(pp.clips), perturbed=perturbed)
                row["end_of_budget"] = _eval_row(last) | {"iteration": last["iteration"]}
            (release_paths(out_dir, slug, job.kind)[1] / ROW_FILE).write_text(
                json.dumps(row, indent=1)
            )
        rows.setdefault(row_name, []).append(row)
        if curve:
            curves.setdefault(curve, {})[label] = release_paths(out_dir, slug, job.kind)[1]
        finished.append(row)
        write_table(ordered_rows(), out_dir, info_now())

    # runs released by an earlier invocation (with this configuration) are reused from out_dir
    # without evaluating them again, and their fine-tunes start from the released student
    to_run = []
    for job in planned:
        row_name, slug, _, _ = outputs[job.name]
        if (row := released_row(job, out_dir, slug, pp.eval_trials)) is not None:
            print(f"[pipeline] {job.name}: released in {out_dir}, reused", flush=True)
            add_row(job, row)
            for later in planned:
                if job.name not in later.after:
                    continue
                later.after = tuple(a for a in later.after if a != job.name)
                if later.kind == "finetune" and not (later.run / "summary.json").is_file():
                    later.init = release_paths(out_dir, slug, job.kind)[0]
        else:
            to_run.append(job)

    _run_jobs(to_run, jobs, show_progress, threads, on_done=add_row)
    rows = ordered_rows()
    info = info_now()
    paths = write_table(rows, out_dir, info)
    paths += write_plots(curves, out_dir)
    return {"rows": rows, "files": [str(p) for p in paths], **info}


def _mean_std(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.4f}"
    return f"{statistics.mean(values):.4f} ± {statistics.stdev(values):.4f}"


def _clip_cell(runs: list[dict], clip: str, side: str | None = None) -> str:
    """A clip's cell over seeds: success (gt_err); robust success. ``side``: read the rows'
    ``held_out`` evaluations instead of their own."""
    runs = [r[side] for r in runs if side in r] if side else runs
    vals = [r["clips"][clip] for r in runs if clip in r["clips"]]
    if not vals:
        return ""
    s = sum(v[0] for v in vals) / len(vals)
    g = sum(v[1] for v in vals) / len(vals)
    rs = [r["clips_robust"][clip] for r in runs if clip in r.get("clips_robust", {})]
    return f"{s:.2f} ({g:.3f})" + (f"; {sum(rs) / len(rs):.2f}" if rs else "")


def write_table(rows: dict[str, list[dict]], out_dir: Path, info: dict) -> list[Path]:
    clips = info["clips"]
    trials = info.get("eval_trials", 0)  # > 0: a robust-success column beside the paper's two
    head = ["Experiment", "Tracking success rate (↑)", "Eval gt_err (↓)"]
    head += [f"Robust success, {trials} trials per clip (↑)"] if trials else []
    md = [
        "# Table 1: tracking success rate and eval gt_err",
        "",
        f"preset `{info['preset']}`, clips {', '.join(clips)}, seeds {info['seeds']}; "
        f"training {info['train_wall_s'] / 60:.0f} min in all ({info['jobs']} at a time), this "
        f"command {info['wall_s'] / 60:.0f} min. Each cell: success (gt_err m); mean ± std over "
        "seeds. Every number is `polymimic eval` of the checkpoint listed below"
        + (
            f" (robust: `--trials {trials}`, trial seed 0; a clip cell ends with its robust "
            "success)."
            if trials
            else "."
        ),
        *(
            [
                "",
                f"**Partial**: {info['finished_trainings']} of {info['planned_trainings']} "
                "trainings finished; the pipeline resumes the others when run again.",
            ]
            if info.get("finished_trainings", 0) < info.get("planned_trainings", 0)
            else []
        ),
        "",
    ]
    held_out = info.get("held_out") or []
    if held_out:
        head += [f"Held-out clips, zero-shot: {'robust ' if trials else ''}success (↑)"]
        md += [f"Held-out clips (no training saw them): {', '.join(held_out)}.", ""]
    wide = len(clips) + len(held_out) > 8  # per-clip cells in a table of their own, clips as rows
    cell_clips = [] if wide else clips
    md += [
        "| " + " | ".join([*head, *cell_clips]) + " |",
        "|" + "---|" * (len(head) + len(cell_clips)),
    ]
    csv_rows = []
    for name, runs in rows.items():
        succ = _mean_std([r["success"] for r in runs])
        gt = _mean_std([r["gt_err"] for r in runs])
        cells = [_clip_cell(runs, c) for c in cell_clips]
        robust = [_mean_std([r["robust_success"] for r in runs])] if trials else []
        key = "robust_success" if trials else "success"
        held = [r["held_out"][key] for r in runs if "held_out" in r]
        zero_shot = [_mean_std(held) if held else ""] if held_out else []
        md.append("| " + " | ".join([name, succ, gt, *robust, *zero_shot, *cells]) + " |")
        for i, r in enumerate(runs):
            row = {"experiment": name, "seed": r.get("seed", i)}
            row.update(success=r["success"], gt_err=r["gt_err"])
            if trials:
                row["robust_success"] = r["robust_success"]
            if held_out:
                h = r.get("held_out", {})
                row["held_out_success"] = h.get("success", "")
                row["held_out_robust_success"] = h.get("robust_success", "")
            for key in ("checkpoint", "samples", "train_wall_s", "best_iteration"):
                row[key] = r.get(key, "")
            for c in clips:
                if c in r["clips"]:
                    row[f"{c}_success"] = int(r["clips"][c][0])
                    row[f"{c}_gt_err"] = round(r["clips"][c][1], 6)
            csv_rows.append(row)
    if wide:
        unified = [n for n in rows if not n.startswith("Stage 1")]
        md += [
            "",
            "Per clip, success (gt_err m)" + ("; robust success" if trials else "")
            + ", mean over seeds; `expert`: the clip's stage-1 expert"
            + (" (held-out clips: zero-shot)" if held_out else "") + ":",
            "",
            "| " + " | ".join(["clip", "expert", *unified]) + " |",
            "|" + "---|" * (2 + len(unified)),
        ]  # fmt: skip
        for c in [*clips, *held_out]:
            expert = _clip_cell(rows.get(f"Stage 1: Expert {c}", []), c)
            side = "held_out" if c in held_out else None
            cells = [_clip_cell(rows[n], c, side) for n in unified]
            md.append("| " + " | ".join([c, expert, *cells]) + " |")
    out_dir.mkdir(parents=True, exist_ok=True)
    md_path, csv_path = out_dir / "table1.md", out_dir / "table1.csv"
    md += [
        "",
        "| Experiment | seed | checkpoint | samples | training (min) | best epoch |",
        "|---|---|---|---|---|---|",
    ]
    for name, runs in rows.items():
        for i, r in enumerate(runs):
            wall = r.get("train_wall_s")
            md.append(
                f"| {name} | {r.get('seed', i)} | `{r.get('checkpoint', '')}` | "
                f"{r.get('samples') or ''} | "
                f"{'' if wall is None else f'{wall / 60:.1f}'} | "
                f"{r.get('best_iteration') or ''} |"
            )
    ends = [(name, r) for name, runs in rows.items() for r in runs if "end_of_budget" in r]
    if ends:
        md += [
            "",
            "Stage 3 at the end of its budget (the run's last checkpoint, released as "
            "`checkpoints/<row>_end.pt`):",
            "",
            "| Experiment | seed | iteration | success | gt_err | robust success |",
            "|---|---|---|---|---|---|",
        ]
        for name, r in ends:
            e = r["end_of_budget"]
            robust = f"{e['robust_success']:.4f}" if "robust_success" in e else ""
            md.append(
                f"| {name} | {r.get('seed', '')} | {e['iteration']} | {e['success']:.4f} | "
                f"{e['gt_err']:.4f} | {robust} |"
            )
    atomic_write(md_path, lambda t: Path(t).write_text("\n".join(md) + "\n"))
    header = [
        "experiment",
        "seed",
        "success",
        "gt_err",
        *(["robust_success"] if trials else []),
        *(["held_out_success", "held_out_robust_success"] if held_out else []),
        "checkpoint",
        "samples",
        "train_wall_s",
        "best_iteration",
    ]
    for c in clips:
        header += [f"{c}_success", f"{c}_gt_err"]

    def write_csv(t):
        with open(t, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=header)
            w.writeheader()
            w.writerows(csv_rows)

    atomic_write(csv_path, write_csv)
    json_path = out_dir / "table1.json"
    atomic_write(json_path, lambda t: Path(t).write_text(json.dumps({"info": info, "rows": rows})))
    return [md_path, csv_path, json_path]


def write_plots(curves: dict[str, dict[str, Path]], out_dir: Path) -> list[Path]:
    from polymimic.eval.plots import plot_success

    paths = []
    titles = {"stage2": "Stage 2: distillation", "stage3": "Stage 3: PPO fine-tune and baseline"}
    for key, runs in curves.items():
        paths.append(plot_success(runs, out_dir / f"success_{key}.png", titles.get(key, key)))
    return paths
