"""Does a unified policy track my motion? `polymimic track MOTION_FILE... [--adapt MINUTES]`.

Per motion file (BVH, AMASS SMPL-H / SMPL-X npz, SMPL pickle): import and retarget it with the
importer (:func:`polymimic.motion.importer.import_clips`), check it with the retarget quality
check (:func:`polymimic.motion.quality.check_clip`), refuse what the humanoid cannot do
(:func:`trackability`, limits in :class:`TrackLimits`), then run the policy with the shared
evaluator's loop: the nominal rollout and the seeded perturbed trials
(:func:`evaluate_clips`). The verdict (:func:`verdict`) is "tracked" (robust success at least
:attr:`TrackLimits.tracked_robust_success`), "lost at T s" or "not trackable because ...".

``--adapt MINUTES`` fine-tunes the policy with PPO on the new clips plus a replay of the clips
it was trained on (so that it does not forget them), from the pipeline's stage-3 settings
(:func:`adapt_config`), with the evaluator's perturbations drawn at every training reset.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from polymimic import humanoid
from polymimic.configs import Config, merge, param
from polymimic.errors import UserError
from polymimic.eval.core import PerturbedEvalConfig
from polymimic.eval.evaluate import evaluate_policy
from polymimic.learn.config import TrainConfig, finetune_config
from polymimic.learn.pipeline import PIPELINE_PRESETS
from polymimic.motion.clip import Clip, forward_kinematics, save_clip
from polymimic.motion.importer import import_clips
from polymimic.motion.quality import PLAUSIBILITY_GOALS, check_clip, source_for, sustained_max
from polymimic.motion.retarget import true_runs


@dataclass(frozen=True)
class TrackLimits(Config):
    """What `polymimic track` asks of a clip before it runs a policy on it, and of the
    perturbed trials for the verdict "tracked". None of the 31 shipped ACCAD takes (runs,
    leaps, a cartwheel) comes near them: over 0.1 s their hinges peak at 11.1 rad/s and their
    pelvis at 4.9 m/s (both C03_Run); the longest flight is 0.37 s (B18_WalkToLeapToWalk)."""

    min_duration_s: float = param(1.0, "s; shorter clips give too few control steps", gt=0)
    airborne_m: float = param(
        0.05, "m; the clip's lowest point this far above the floor: airborne", gt=0
    )
    # a ballistic flight of 1 s lifts the body by g/8 = 1.2 m, beyond any human jump
    max_airborne_s: float = param(1.0, "s; the longest airborne stretch", gt=0)
    # the evaluator's own bound on a clip's height error (perturb.MAX_HEIGHT_OFFSET_M)
    max_penetration_m: float = param(0.05, "m; the deepest point below the floor", gt=0)
    max_hinge_speed_rad_s: float = param(
        25.0, "rad/s; the fastest hinge, lasting speed_window_s (2x the shipped takes')", gt=0
    )
    max_pelvis_speed_m_s: float = param(
        PLAUSIBILITY_GOALS["pelvis_speed_m_s"],
        "m/s; the fastest pelvis, lasting speed_window_s (a sprinter's)",
        gt=0,
    )
    # one-frame spikes (retarget flips) are the quality check's jump figure, not a speed
    speed_window_s: float = param(0.1, "s; a speed counts if it lasts this long", gt=0)
    tracked_robust_success: float = param(
        0.75, "share of perturbed trials within 0.5 m for the verdict 'tracked'", ge=0, le=1
    )


LIMITS = TrackLimits()

# The perturbations --adapt trains with: the evaluator's magnitudes (pushes off, as `--trials`).
ADAPT_PERTURBATION = PerturbedEvalConfig().magnitudes


# -------------------------------------------------------------------------------- the clip


def longest_run(mask: np.ndarray) -> tuple[int, int]:
    """(length, first index) of the longest run of True in a (T,) bool array; (0, 0) if none."""
    runs = true_runs(np.asarray(mask, dtype=bool))
    if not runs:
        return 0, 0
    start, end = max(runs, key=lambda r: r[1] - r[0])  # the first of equally long runs
    return int(end - start), int(start)


def trackability(clip: Clip, lowest: np.ndarray, limits: TrackLimits = LIMITS) -> dict:
    """The figures of a clip that decide whether the humanoid can track it at all; ``lowest``
    (T, 24): the lowest geometry point of each body per frame (forward_kinematics')."""
    gap = lowest.min(axis=1)
    frames, first = longest_run(gap > limits.airborne_m)
    hinge_speed = np.abs(clip.qvel[:, 6:])  # (T, 69) rad/s
    hinge = [sustained_max(w, clip.fps, limits.speed_window_s) for w in hinge_speed.T]
    pelvis = np.linalg.norm(clip.body_lin_vel[:, humanoid.BODY_INDEX["Pelvis"]], axis=-1)
    fastest = int(np.argmax(hinge))
    return {
        "duration_s": round(clip.duration, 4),
        "airborne_s": round(frames / clip.fps, 4),
        "airborne_from_s": round(first / clip.fps, 4),
        "penetration_m": round(float(max(0.0, -gap.min())), 4),
        "hinge_speed_rad_s": round(float(hinge[fastest]), 3),
        "fastest_hinge": humanoid.JOINT_NAMES[fastest],
        "pelvis_speed_m_s": round(sustained_max(pelvis, clip.fps, limits.speed_window_s), 3),
    }


def untrackable_reasons(fig: dict, limits: TrackLimits = LIMITS) -> list[str]:
    """Why a clip with :func:`trackability` figures ``fig`` cannot be tracked (empty: it can)."""
    lim, reasons = limits, []
    if fig["duration_s"] < lim.min_duration_s:
        reasons.append(f"it is too short ({fig['duration_s']:.2f} s < {lim.min_duration_s:g} s)")
    if fig["airborne_s"] > lim.max_airborne_s:
        reasons.append(
            f"it leaves the floor for {fig['airborne_s']:.2f} s from {fig['airborne_from_s']:.2f}"
            f" s (its lowest point over {lim.airborne_m * 100:g} cm up; a human jump's flight "
            f"lasts under {lim.max_airborne_s:g} s)"
        )
    if fig["penetration_m"] > lim.max_penetration_m:
        reasons.append(
            f"it penetrates the floor by {fig['penetration_m'] * 100:.1f} cm (limit "
            f"{lim.max_penetration_m * 100:g} cm)"
        )
    hinge = f"hinge {fig['fastest_hinge']}"
    speeds = (
        (hinge, fig["hinge_speed_rad_s"], lim.max_hinge_speed_rad_s, "rad/s"),
        ("pelvis", fig["pelvis_speed_m_s"], lim.max_pelvis_speed_m_s, "m/s"),
    )
    for part, value, limit, unit in speeds:
        if value > limit:
            reasons.append(
                f"it moves faster than the humanoid's limits ({part} at {value:.1f} {unit} for "
                f"{lim.speed_window_s:g} s; limit {limit:g} {unit})"
            )
    return reasons


@dataclass
class Take:
    """One clip of a motion file, imported, stored for the policy's envs and checked."""

    source: Path  # the motion file
    clip: Clip
    path: Path  # the clip file the envs load (absolute)
    check: dict  # the retarget quality check's row (polymimic.motion.quality.check_clip)
    figures: dict  # trackability()
    reasons: list[str]  # untrackable_reasons(); empty: the policy runs on it

    @property
    def name(self) -> str:
        return self.clip.name

    @property
    def missed_goals(self) -> list[str]:
        return [goal for goal, ok in self.check.get("goals", {}).items() if not ok]


def import_takes(
    source: Path,
    clips_dir: Path,
    taken: dict[str, Path],
    model: mujoco.MjModel | None = None,
    limits: TrackLimits = LIMITS,
    **options,
) -> list[Take]:
    """Import, retarget and check every clip of one motion file (``options``: the importer's
    fps, fps_in, up) and store each as ``clips_dir/<name>.npz``; ``taken`` (clip name -> its
    file) gains them, and a name already in it is refused before anything is written. A file
    that cannot be read raises the importer's one-line UserError."""
    model = model or humanoid.load_model()
    source = Path(source)
    clips = import_clips(source, **options)
    for clip in clips:
        if clip.name in taken:
            raise UserError(
                f"{source}: its clip '{clip.name}' has the name of {taken[clip.name]}'s; "
                "track them in separate commands (or --out folders) or rename one"
            )
    scaled = None
    if source.suffix.lower() == ".bvh":  # the fidelity figures need the source's joints
        scaled = source_for(source, clips[0].fps)
    takes = []
    for clip in clips:
        *_, lowest = forward_kinematics(model, clip.qpos)
        figures = trackability(clip, lowest, limits)
        path = save_clip(clip, Path(clips_dir) / f"{clip.name}.npz").resolve()
        taken[clip.name] = source
        check = check_clip(clip, scaled, model)
        takes.append(Take(source, clip, path, check, figures, untrackable_reasons(figures, limits)))
    return takes


# -------------------------------------------------------------------------------- the policy


def evaluate_clips(
    policy, clips: list[str], names: list[str], perturbed: PerturbedEvalConfig
) -> dict[str, dict]:
    """The shared evaluator's nominal rollout and perturbed trials of ``policy`` (a loaded
    Policy) on ``clips`` (names or clip files; :func:`polymimic.eval.evaluate.evaluate_policy`),
    per clip keyed by ``names``, with the clip time of the first failure: ``lost_at_s`` of the
    nominal rollout and ``trial_lost_at_s`` the earliest of the failed trials (None where none
    failed)."""
    results = evaluate_policy(policy, clips, perturbed)["clips"]
    out = {}
    for clip, name in zip(clips, names, strict=True):
        r = results[clip]
        lost = [f["start_s"] + f["first_failure_s"] for f in r["failed"]]
        out[name] = {
            **r,
            "lost_at_s": r["first_failure_s"],
            "trial_lost_at_s": round(min(lost), 4) if lost else None,
        }
    return out


def verdict(take: Take, result: dict | None, limits: TrackLimits = LIMITS) -> tuple[str, str]:
    """("tracked" | "lost" | "not trackable", the one-line verdict) of a take and its
    :func:`evaluate_clips` result (None for a take that was not run)."""
    if take.reasons:
        return "not trackable", f"{take.name}: not trackable because {'; '.join(take.reasons)}"
    r = result
    passed = r["trials"] - r["failed_trials"]
    figures = (
        f"robust success {r['robust_success']:.2f} ({passed}/{r['trials']} perturbed trials), "
        f"gt_err {r['gt_err']:.3f} m nominal, {r['robust_gt_err']:.3f} m perturbed"
    )
    if r["success"] and r["robust_success"] >= limits.tracked_robust_success:
        return "tracked", f"{take.name}: tracked: {figures}"
    if r["success"]:
        lost, where = r["trial_lost_at_s"], "a perturbed trial; the nominal rollout tracks"
    else:
        lost, where = r["lost_at_s"], "the nominal rollout"
    return "lost", (
        f"{take.name}: lost at {lost:.2f} s of {take.clip.duration:.2f} s ({where}): {figures}"
    )


# -------------------------------------------------------------------------------- --adapt


# the share of the --adapt episodes that start on the new clips; the replay gets the rest. With
# every clip sampled alike, a new take among the 23 of a leave-out policy got 1/24 of 10 minutes
# (~50 k samples) and was not learnt, while its warm-started expert needed 0.66 M on its own
ADAPT_NEW_CLIP_SHARE = 0.5
# PPO settings of --adapt over the preset's stage 3, measured on two lost takes of the leave-out
# policy (walk_turn_right, swing_take1; results/accad31_leave_out/track/), 1.1 M samples each.
# Stage 3's actor lr (2e-5) with the KL anchor on every state did not learn walk_turn_right
# (0.38 -> 0.12); lr 1e-4 without an anchor learnt it (1.00) and forgot the replay (0.73 ->
# 0.47). lr 1e-4 with the anchor on the replay's states only (unanchored_clips), weight 1:
# walk_turn_right 0.88 with the replay kept (+0.005), swing_take1 1.00 with the replay -0.033.
# With the replay guard below, weight 2: swing_take1 0.88 (+0.005), walk_turn_right 0.62
# (+0.000); weight 1.5: swing_take1 1.00 (-0.011), walk_turn_right 0.62 (+0.016). No weight
# tracked both; 1.5 with the guard is the one that never cost the replay more than 0.02.
# A critic fitted for 20 updates is enough for one new clip.
ADAPT_PPO = {"actor_lr": 1e-4, "critic_warmup_iterations": 20, "anchor_kl_coef": 1.5}
# the bound on what adapting may cost the replay: the adapted checkpoint is the one that
# tracks the new clips best among those within this of the initial policy on the replay
ADAPT_REPLAY_TOLERANCE = 0.02


def adapt_config(
    student,
    clips: list[str],
    minutes: float,
    preset: str = "robust",
    overrides: list[str] | None = None,
    new_clips: int = 0,
) -> TrainConfig:
    """The PPO fine-tune of ``student`` (a loaded Policy) on ``clips`` for ``minutes``: the
    pipeline preset's stage-3 settings (``finetune``) from the student's network and env, on
    the cpu backend, with the evaluator's perturbations drawn at every reset; the first
    ``new_clips`` of ``clips`` share ADAPT_NEW_CLIP_SHARE of the episodes and the others (the
    replay) the rest, the KL anchor applies on the replay's states only (the new clips' are
    ``unanchored_clips``) and the best checkpoint keeps the replay within
    ADAPT_REPLAY_TOLERANCE; ``overrides`` (``FIELD=VALUE`` of the TrainConfig) win."""
    if preset not in PIPELINE_PRESETS:
        known = ", ".join(PIPELINE_PRESETS)
        raise UserError(f"unknown pipeline preset '{preset}' (choose from {known})")
    if not minutes > 0:
        raise UserError(f"--adapt takes minutes > 0, got {minutes}")
    return finetune_config(
        merge(PIPELINE_PRESETS[preset].finetune, {"ppo": ADAPT_PPO}),
        student,
        overrides,
        clips=tuple(clips),
        max_minutes=float(minutes),
        env={"backend": "cpu", "perturb": dataclasses.asdict(ADAPT_PERTURBATION)},
        clip_weights=_adapt_weights(len(clips), new_clips),
        unanchored_clips=tuple(clips[:new_clips]),
        replay_tolerance=ADAPT_REPLAY_TOLERANCE if 0 < new_clips < len(clips) else None,
    )


def _adapt_weights(num_clips: int, new_clips: int) -> tuple[float, ...]:
    """Sampling weights: ADAPT_NEW_CLIP_SHARE over the first ``new_clips``, the rest over the
    others; () (equal) when either side is empty."""
    replay = num_clips - new_clips
    if new_clips <= 0 or replay <= 0:
        return ()
    share = ADAPT_NEW_CLIP_SHARE
    return (share / new_clips,) * new_clips + ((1 - share) / replay,) * replay


def clip_label(clip: str) -> str:
    """A clip as the tables show it: a clip file by its stem, a dataset clip by its name."""
    return Path(clip).stem if clip.endswith(".npz") else clip
