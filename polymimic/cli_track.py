"""`polymimic track MOTION_FILE... [--adapt MINUTES]`: does the unified policy track my motion?

The machinery is :mod:`polymimic.track`; this module reads the command line, prints the lines
and writes ``--out``: ``clips/<name>.npz`` (the imported clips), ``<name>.mp4`` (the nominal
rollout beside its reference), ``track.json`` (every figure) and, with ``--adapt``, ``adapt/``
(the fine-tune's run folder) and ``adapted.pt`` (its best policy, then ``<name>.adapted.mp4``).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from polymimic.cli_train import _add_set, checkpoint_arg
from polymimic.errors import UserError
from polymimic.utils import atomic_write, check_output_dir, remove_stale_tmp

DEFAULT_TRIALS = 8


def _perturbed(args):
    from polymimic.configs import merge
    from polymimic.eval.core import PerturbedEvalConfig

    try:
        return merge(PerturbedEvalConfig(), {"trials": args.trials, "seed": args.trial_seed})
    except UserError as e:
        raise UserError(f"--trials/--trial-seed: {e}") from None


def _import_all(args, clips_dir: Path) -> tuple[list, list[tuple[str, str]]]:
    """Every clip of every file (folders searched), and the (file, error) of each file that
    failed; without --keep-going the first failure is raised."""
    from polymimic import humanoid
    from polymimic.motion.importer import expand_sources
    from polymimic.track import import_takes

    model = humanoid.load_model()
    takes, failures, taken = [], [], {}
    options = {"fps": args.fps, "fps_in": args.fps_in, "up": args.up}
    for source in args.files:
        try:
            files = expand_sources([Path(source)])
        except UserError as e:
            files = []
            _failed(args, failures, source, e)
        for f in files:
            try:
                new = import_takes(f, clips_dir, taken, model, **options)
            except UserError as e:
                _failed(args, failures, str(f), e)
                continue
            for t in new:
                check = "ok" if t.check["ok"] else f"misses {', '.join(t.missed_goals)}"
                print(
                    f"{f}: {t.name}, {t.clip.duration:.2f} s ({t.clip.num_frames} frames); "
                    f"retarget check {check}"
                )
            takes += new
    return takes, failures


def _failed(args, failures: list, source: str, error: UserError) -> None:
    if not args.keep_going:
        raise error
    text = " ".join(str(error).split())
    print(f"polymimic: error: {text}", file=sys.stderr)
    failures.append((source, text))


def _clip_rows(takes, results: dict, verdicts: dict) -> list[dict]:
    rows = []
    for t in takes:
        kind, line = verdicts[t.name]
        rows.append({
            "name": t.name, "source": str(t.source), "clip_file": str(t.path),
            "duration_s": t.clip.duration, "verdict": kind, "line": line,
            "reasons": t.reasons, "trackability": t.figures, "check": t.check,
            "eval": results.get(t.name),
        })  # fmt: skip
    return rows


def _write_report(path: Path, report: dict) -> None:
    text = json.dumps(report, indent=2, default=str)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def _render(policy, takes, out: Path, args, suffix: str = "") -> list[str]:
    from polymimic.viz.rollout import render_policy

    paths = []
    for t in takes:
        video = out / f"{t.name}{suffix}.mp4"
        info = render_policy(policy, str(t.path), video, width=args.width, height=args.height)
        print(f"wrote {video} ({info['frames']} frames, gt_err {info['gt_err_mean']:.3f} m)")
        paths.append(str(video))
    return paths


def _group_means(results: dict, names: list[str]) -> dict:
    pick = [results[n] for n in names]
    return {
        "robust_success": sum(r["robust_success"] for r in pick) / len(pick),
        "gt_err": sum(r["gt_err"] for r in pick) / len(pick),
        "robust_gt_err": sum(r["robust_gt_err"] for r in pick) / len(pick),
    }


def _adapt(args, policy, run_takes, results: dict, perturbed, out: Path) -> dict:
    """--adapt: fine-tune on the new clips plus a replay of the policy's own, then print and
    return the before/after figures on both."""
    from polymimic.learn.train import PPOTrainer
    from polymimic.policy.checkpoint import slim_checkpoint
    from polymimic.policy.loader import load_policy
    from polymimic.track import adapt_config, clip_label, evaluate_clips, verdict

    replay = list(policy.clips)
    replay_names = [clip_label(c) for c in replay]
    new_names = [t.name if t.name not in replay_names else f"{t.name} (new)" for t in run_takes]
    clips = [str(t.path) for t in run_takes] + replay
    names = new_names + replay_names
    print(f"adapt: evaluating the policy on its {len(replay)} training clip(s) (the replay)")
    before = {n: results[t.name] for n, t in zip(new_names, run_takes, strict=True)}
    before.update(evaluate_clips(policy, replay, replay_names, perturbed))
    cfg = adapt_config(policy, clips, args.adapt, args.preset, args.set, new_clips=len(run_takes))
    print(f"adapt: {args.adapt:g} min of PPO on {len(clips)} clips ({len(run_takes)} new)")
    run = out / "adapt"
    summary = PPOTrainer(cfg, run, init_checkpoint=policy.path, kind="finetune").train()
    if summary["stop_reason"] == "diverged":
        raise UserError(f"{run}: the fine-tune diverged ({summary['diverged']}); nothing adapted")
    adapted = slim_checkpoint(run / "checkpoints" / "best.pt", out / "adapted.pt")
    after_policy = load_policy(adapted, backend="cpu")
    after = evaluate_clips(after_policy, clips, names, perturbed)
    best = summary["best"] or {}
    print(
        f"adapted: {adapted} (stop {summary['stop_reason']}, {summary['samples']} samples in "
        f"{summary['wall_s'] / 60:.1f} min, best at iteration {best.get('iteration')})"
    )
    width = max(len(n) for n in [*names, "replay clips (00)"])
    print(f"{'clip':<{width}}  robust before -> after   gt_err before -> after [m]")
    groups = {f"new clips ({len(new_names)})": new_names}
    groups[f"replay clips ({len(replay_names)})"] = replay_names
    table = {n: (before[n], after[n]) for n in names}
    table.update({g: (_group_means(before, m), _group_means(after, m)) for g, m in groups.items()})
    for n, (b, a) in table.items():
        print(
            f"{n:<{width}}  {b['robust_success']:>13.2f} -> {a['robust_success']:<5.2f}   "
            f"{b['gt_err']:>13.3f} -> {a['gt_err']:.3f}"
        )
    lines = []
    for n, t in zip(new_names, run_takes, strict=True):
        lines.append("after adapting: " + verdict(t, after[n])[1])
        print(lines[-1])
    videos = [] if args.no_video else _render(after_policy, run_takes, out, args, ".adapted")
    return {
        "checkpoint": str(adapted), "run": str(run), "summary": summary, "config_minutes":
        args.adapt, "before": before, "after": after,
        "groups": {g: {"before": table[g][0], "after": table[g][1]} for g in groups},
        "verdicts_after": lines, "videos": videos,
    }  # fmt: skip


def _cmd_track(args) -> None:
    from polymimic.configs import to_dict
    from polymimic.dataset import track_policy
    from polymimic.policy.loader import load_policy
    from polymimic.track import LIMITS, adapt_config, evaluate_clips, verdict

    t0 = time.perf_counter()
    if args.adapt is None and (args.set or args.preset):
        raise UserError("--preset and --set are settings of --adapt MINUTES")
    out = check_output_dir(args.out)
    if (out / "adapt" / "checkpoints" / "last.pt").exists() and args.adapt is not None:
        raise UserError(f"--out {out}: holds an earlier adaptation ({out / 'adapt'}); remove it "
                        "or choose another --out")  # fmt: skip
    perturbed = _perturbed(args)
    ckpt = args.checkpoint or track_policy()
    policy = load_policy(ckpt, backend="cpu")
    if args.adapt is not None:  # its settings refused now, not after the evaluation
        args.preset = args.preset or "robust"
        adapt_config(policy, list(policy.clips), args.adapt, args.preset, args.set)
    print(f"policy: {ckpt} ({policy.kind or 'policy'} of {len(policy.clips)} clip(s))")
    clips_dir = out / "clips"
    for folder in (out, clips_dir):
        remove_stale_tmp(folder)

    takes, failures = _import_all(args, clips_dir)
    run_takes = [t for t in takes if not t.reasons]
    results = {}
    if run_takes:
        results = evaluate_clips(
            policy, [str(t.path) for t in run_takes], [t.name for t in run_takes], perturbed
        )
    verdicts = {t.name: verdict(t, results.get(t.name)) for t in takes}
    for _, line in verdicts.values():
        print(line)
    verdict_s = time.perf_counter() - t0
    counts = {k: sum(v[0] == k for v in verdicts.values()) for k in ("tracked", "lost")}
    untrackable = len(takes) - sum(counts.values())
    print(
        f"{len(takes)} clip(s): {counts['tracked']} tracked, {counts['lost']} lost, "
        f"{untrackable} not trackable ({perturbed.trials} perturbed trials each, seed "
        f"{perturbed.seed}, tracked = robust success >= {LIMITS.tracked_robust_success:g}); "
        f"verdicts in {verdict_s:.1f} s"
    )
    report = {
        "policy": str(ckpt), "perturbed_eval": to_dict(perturbed), "limits": to_dict(LIMITS),
        "clips": _clip_rows(takes, results, verdicts), "verdict_s": round(verdict_s, 2),
        "failures": [{"file": f, "error": e} for f, e in failures],
    }  # fmt: skip
    _write_report(out / "track.json", report)
    if not args.no_video:
        report["videos"] = _render(policy, run_takes, out, args)
    if args.adapt is not None:
        if not run_takes:
            raise UserError("--adapt: no clip to adapt to (none was trackable)")
        report["adapt"] = _adapt(args, policy, run_takes, results, perturbed, out)
    report["wall_s"] = round(time.perf_counter() - t0, 2)
    _write_report(out / "track.json", report)
    print(f"wrote {out / 'track.json'}")
    if failures:
        listed = "; ".join(e if f in e else f"{f} ({e})" for f, e in failures)
        raise UserError(f"{len(failures)} file(s) failed: {listed}")


def _positive_minutes(text: str) -> float:
    import argparse

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected minutes, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected minutes > 0, got {text}")
    return value


def add_commands(sub) -> None:
    t = sub.add_parser(
        "track",
        help="import motion files and run a unified policy on them: tracked / lost / not "
        "trackable, a video, and optionally a fine-tune on them (--adapt)",
    )
    t.add_argument(
        "files", nargs="+",
        help="motion files or folders (.bvh, AMASS .npz, .pkl, or clip .npz from motions import)",
    )  # fmt: skip
    t.add_argument(
        "--checkpoint",
        type=checkpoint_arg,
        help="a checkpoint file or released model (default: the released ACCAD-31 policy, "
        "`accad31`: polymimic/models/released.toml names it)",
    )
    t.add_argument(
        "--trials", type=int, default=DEFAULT_TRIALS,
        help=f"perturbed trials per clip (default {DEFAULT_TRIALS})",
    )  # fmt: skip
    t.add_argument("--trial-seed", type=int, default=0, help="seed of the trials (default 0)")
    t.add_argument("--out", default="track_out", help="output folder (default: ./track_out)")
    t.add_argument("--no-video", action="store_true", help="no videos of the rollouts")
    t.add_argument("--width", type=int, default=320, help="video width")
    t.add_argument("--height", type=int, default=180, help="video height")
    t.add_argument(
        "--keep-going", action="store_true",
        help="a file that cannot be read is reported and the others still run (exit 2 at the end)",
    )  # fmt: skip
    t.add_argument("--fps", type=float, default=30.0, help="frame rate of the imported clips")
    t.add_argument("--fps-in", type=float, help="the frame rate of sources that state none")
    t.add_argument(
        "--up", choices=["auto", "y", "z"], default="auto",
        help="the sources' up axis (default auto: the file's up_axis key, else detected)",
    )  # fmt: skip
    t.add_argument(
        "--adapt", type=_positive_minutes, metavar="MINUTES",
        help="then fine-tune the policy for MINUTES on the new clips plus its own (replay) "
        "and report before / after on both",
    )  # fmt: skip
    t.add_argument(
        "--preset", help="--adapt: the pipeline preset whose stage-3 settings it uses (robust)"
    )
    _add_set(t, "of the --adapt fine-tune, e.g. --set ppo.actor_lr=1e-5 --set eval_trials=4")
    t.set_defaults(func=_cmd_track)
