"""Training and evaluation subcommands (stage 1-3 and the shared evaluator)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from polymimic.dataset import (
    SHIPPED_EXPERTS,
    demo_policy,
    released_models,
    resolve_checkpoint,
    track_policy,
)
from polymimic.errors import UserError
from polymimic.utils import check_output_dir, check_output_file, remove_stale_tmp


def checkpoint_arg(text: str) -> Path:
    """argparse type of --checkpoint: a path or a released model's name (`polymimic models`)."""
    try:
        return resolve_checkpoint(text)
    except UserError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _check_clips(names) -> list[str]:
    """Clip names, each group of the dataset spec replaced by its clips, each clip checked."""
    from polymimic.dataset import expand_clips, resolve_clip

    names = expand_clips(names)
    for n in names:
        resolve_clip(n)  # raises a one-line UserError for unknown / missing clips
    return list(names)


def _report(summary: dict, run: Path) -> None:
    """Print a run's summary; a diverged run ends in one line naming its last good checkpoint."""
    print(json.dumps(summary, indent=2))
    if summary["stop_reason"] == "diverged":
        saved = summary["checkpoint_iteration"]
        kept = (
            f"checkpoints/last.pt (iteration {saved}) is the last good one"
            if saved is not None
            else "no checkpoint was saved before"
        )
        raise UserError(
            f"{run}: training diverged in iteration {summary['iteration'] + 1} "
            f"({summary['diverged']}); {kept}"
        )


def _cmd_train_expert(args) -> None:
    from polymimic.learn.config import make_config
    from polymimic.learn.train import PPOTrainer

    run = Path(args.run or f"runs/expert_{args.clip}")
    if args.resume:
        trainer = PPOTrainer(None, run, resume=True, overrides=args.set)
    else:
        overrides = [
            *([f"env.backend={args.backend}"] if args.backend else []),
            *([f"seed={args.seed}"] if args.seed is not None else []),
            *args.set,
        ]
        cfg = make_config(args.preset, overrides, clips=tuple(_check_clips([args.clip])))
        trainer = PPOTrainer(cfg, run, kind="expert", init_checkpoint=args.init)
    _report(trainer.train(), run)


def _perturbed_eval_config(args):
    """The PerturbedEvalConfig of `eval --trials N [--trial-seed S] [--pushes] [--set ...]`,
    or None without --trials; refuses bad values in one line."""
    from polymimic.configs import apply_overrides, merge
    from polymimic.eval.core import PerturbedEvalConfig

    if args.trials is None:
        given = {
            "--trial-seed": args.trial_seed is not None,
            "--pushes": args.pushes,
            "--set": bool(args.set),
        }
        extra = [flag for flag, on in given.items() if on]
        if extra:
            raise UserError(f"{', '.join(extra)} need --trials N (the perturbed evaluation)")
        return None
    fields = {"trials": args.trials, "pushes": args.pushes}
    if args.trial_seed is not None:
        fields["seed"] = args.trial_seed
    try:
        cfg = merge(PerturbedEvalConfig(), fields)
    except UserError as e:
        raise UserError(f"--trials/--trial-seed: {e}") from None
    return apply_overrides(cfg, args.set)


def _cmd_eval(args) -> None:
    from polymimic.eval.evaluate import evaluate_checkpoint, format_results

    clips = _check_clips(args.clips) if args.clips else None
    perturbed = _perturbed_eval_config(args)
    out = Path(args.out) if args.out else Path(f"{Path(args.checkpoint).stem}.eval")  # in cwd
    for suffix in (".json", ".csv"):  # write_results' two files
        check_output_file(out.with_name(out.name + suffix))
    results = evaluate_checkpoint(
        args.checkpoint, clips=clips, backend=args.backend, perturbed=perturbed
    )
    from polymimic.eval.evaluate import write_results

    paths = write_results(results, out)
    print(json.dumps(results, indent=2) if args.json else format_results(results))
    if not args.json:
        print(f"wrote {', '.join(str(p) for p in paths)}")


def _cmd_train_unified(args) -> None:
    """train scratch / train finetune: PPO on all clips (stage 3 and its baseline)."""
    from polymimic.dataset import PAPER_CLIPS
    from polymimic.learn.config import finetune_config, make_config
    from polymimic.learn.train import PPOTrainer

    kind = args.train_command
    run = Path(args.run or f"runs/{kind}")
    if args.resume:
        summary = PPOTrainer(None, run, resume=True, overrides=args.set).train()
    else:
        check_output_dir(run, "--run")  # before loading the student
        clips = tuple(_check_clips(args.clips or PAPER_CLIPS))
        cfg = make_config(args.preset, args.set, clips=clips)
        init = getattr(args, "init", None)
        if kind == "finetune":
            from polymimic.policy.loader import load_policy

            student = load_policy(init)  # validates the file first
            cfg = finetune_config(cfg, student, args.set)
        summary = PPOTrainer(cfg, run, init_checkpoint=init, kind=kind).train()
    _report(summary, run)


def _parse_experts(items: list[str], clips: list[str], experts_dir: str) -> dict:
    from polymimic.learn.pipeline import _expert_path

    experts = {}
    for item in items:
        if "=" not in item:
            raise UserError(f"--expert expects CLIP=CHECKPOINT, got '{item}'")
        clip, path = item.split("=", 1)
        experts[clip] = path
    for clip in clips:
        if clip not in experts:
            found = _expert_path(Path(experts_dir), clip)
            if found is None:
                raise UserError(
                    f"no expert for clip '{clip}': pass --expert {clip}=PATH or put one at "
                    f"{experts_dir}/{clip}.pt"
                )
            experts[clip] = str(found)
    return experts


def _cmd_train_distill(args) -> None:
    from polymimic.dataset import PAPER_CLIPS
    from polymimic.learn.config import make_distill_config
    from polymimic.learn.distill import DistillTrainer

    if args.resume:
        if not args.run:
            raise UserError("--resume needs the --run folder to continue")
        if args.init:
            raise UserError("--init starts a new run from a policy; --resume continues --run")
        summary = DistillTrainer(None, Path(args.run), resume=True, overrides=args.set).train()
        _report(summary, Path(args.run))
        return
    clips = _check_clips(args.clips or PAPER_CLIPS)
    fields = {
        "clips": tuple(clips),
        "experts": _parse_experts(args.expert, clips, args.experts_dir),
    }
    if args.dagger_ratio is not None:
        fields["dagger_ratio"] = args.dagger_ratio
    cfg = make_distill_config(args.preset, args.set, **fields)
    cfg.validate()
    run = Path(args.run or "runs/distill")
    _report(DistillTrainer(cfg, run, init_checkpoint=args.init).train(), run)


def _cmd_pipeline(args) -> None:
    from polymimic.learn.pipeline import run_pipeline

    remove_stale_tmp(check_output_dir(args.out, "--out"))  # Table 1's folder: the pipeline's
    check_output_dir(args.runs, "--runs")  # (each run cleans its own folder)
    ratios = None  # the preset's
    if args.dagger_ratios:
        try:
            ratios = tuple(float(x) for x in args.dagger_ratios.split(","))
        except ValueError:
            raise UserError(
                f"--dagger-ratios expects numbers like 0,0.25,0.75: {args.dagger_ratios}"
            ) from None
    result = run_pipeline(
        preset=args.preset,
        out_dir=args.out,
        runs_dir=args.runs,
        experts_dir=tuple(args.experts_dir),
        dagger_ratios=ratios,
        seeds=args.seeds,
        jobs=args.jobs,
        threads=args.threads,
        overrides=args.set,
    )
    print(Path(args.out, "table1.md").read_text())
    print(f"wall time {result['wall_s']:.0f} s; wrote {', '.join(result['files'])}")


def _cmd_demo(args) -> None:
    """Evaluate the committed unified policy on its clips and render each beside its reference."""
    import time

    from polymimic.eval.evaluate import evaluate_policy, format_results
    from polymimic.policy.loader import load_policy
    from polymimic.viz.rollout import render_policy

    out = check_output_dir(args.out, "--out")
    remove_stale_tmp(out)  # the videos of a killed demo
    if args.checkpoint:
        ckpt = Path(args.checkpoint)
    else:
        name, ckpt = demo_policy()
        print(f"Table 1's best unified policy: {name} ({ckpt})")
        robust = ckpt.parent / ckpt.stem / "eval_robust.json"  # scripts/release_unified.sh
        if robust.is_file():
            r = json.loads(robust.read_text())
            pe = r["perturbed_eval"]
            print(
                f"its robust success: {r['robust_success']:.2f} over {pe['trials']} perturbed "
                f"trials per clip (trial seed {pe['seed']}; `polymimic eval --trials "
                f"{pe['trials']} --trial-seed {pe['seed']}` reproduces it)"
            )
    if not ckpt.is_file():
        raise UserError(f"{ckpt}: no unified policy there (train one: `polymimic pipeline`)")
    t0 = time.perf_counter()
    policy = load_policy(ckpt)
    results = evaluate_policy(policy, clips=_check_clips(args.clips) if args.clips else None)
    print(format_results(results))
    print(f"evaluated {len(results['clips'])} clips in {time.perf_counter() - t0:.1f} s")
    for clip in results["clips"]:
        info = render_policy(
            policy,
            clip,
            out / f"{clip}.mp4",
            seconds=args.seconds,
            width=args.width,
            height=args.height,
        )
        print(f"wrote {info['path']} ({info['frames']} frames, gt_err {info['gt_err_mean']:.3f} m)")


def _cmd_models(args) -> None:
    models = released_models()
    demo, track = demo_policy()[1], track_policy()
    if args.json:
        rows = [{"name": m.name, "kind": m.kind, "path": str(m.path)} for m in models.values()]
        print(json.dumps(rows, indent=2))
        return
    width = max(len(name) for name in models)
    print(f"{'name':<{width}}  {'kind':<7}  path")
    for m in models.values():
        note = {demo: "  (the demo's)", track: "  (track's)"}.get(m.path, "")
        print(f"{m.name:<{width}}  {m.kind:<7}  {m.path}{note}")


def _cmd_plot(args) -> None:
    from polymimic.eval.plots import plot_runs

    out = plot_runs(args.runs, check_output_file(args.out), x=args.x)
    print(f"wrote {out}")


def _cmd_config(args) -> None:
    """Every field of a preset (after --set): path, type, value, allowed range and doc."""
    from polymimic.configs import apply_overrides, describe, to_dict
    from polymimic.learn.config import DISTILL_PRESETS, TRAIN_PRESETS
    from polymimic.learn.pipeline import PIPELINE_PRESETS

    presets = {"train": TRAIN_PRESETS, "distill": DISTILL_PRESETS, "pipeline": PIPELINE_PRESETS}
    table = presets[args.kind]
    if args.preset not in table:
        raise UserError(f"unknown {args.kind} preset '{args.preset}' (choose from {list(table)})")
    cfg = apply_overrides(table[args.preset], args.set)
    if args.json:
        print(json.dumps(to_dict(cfg), indent=2))
        return
    rows = describe(cfg)
    width = max(len(r["field"]) for r in rows)
    for r in rows:
        value = json.dumps(r["value"]) if not isinstance(r["value"], str) else r["value"]
        rng = f"  [{r['range']}]" if r["range"] else ""
        print(f"{r['field']:<{width}}  {r['type']:<16} {value:<14}{rng}  {r['doc']}".rstrip())


def _add_set(parser, example: str = "e.g. --set ppo.actor_lr=1e-4 --set env.reward.w_gp=0.6"):
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help=f"override a config field ({example}); `polymimic config` lists every field",
    )


def add_commands(sub) -> None:
    t = sub.add_parser("train", help="train policies (stage 1 experts, stage 2/3 unified)")
    tsub = t.add_subparsers(dest="train_command", required=True)
    te = tsub.add_parser("expert", help="stage 1: a PPO tracking expert for one clip")
    te.add_argument("--clip", default="walk")
    te.add_argument("--preset", default="cpu", help="cpu | paper | tiny")
    te.add_argument("--run", help="run folder (default runs/expert_<clip>)")
    te.add_argument("--resume", action="store_true", help="continue the run in --run")
    te.add_argument("--seed", type=int)
    te.add_argument(
        "--init",
        help="warm start: the actor (weights and normaliser) of this checkpoint, e.g. an older "
        "expert or a unified policy; this run's own config (physics, perturbations) applies",
    )
    _add_set(te)
    te.add_argument("--backend", choices=["cpu", "warp"], help="physics backend (env.backend)")
    te.set_defaults(func=_cmd_train_expert)

    for kind, help_ in (
        ("scratch", "stage 3 baseline: PPO on all clips from random weights"),
        ("finetune", "stage 3: PPO on all clips from a distilled student"),
    ):
        tu = tsub.add_parser(kind, help=help_)
        if kind == "finetune":
            tu.add_argument(
                "--init", required=True, type=checkpoint_arg, help="student checkpoint (stage 2)"
            )
        tu.add_argument("--clips", nargs="*", help="default: the paper's six clips")
        tu.add_argument("--preset", default="cpu")
        tu.add_argument("--run")
        tu.add_argument("--resume", action="store_true")
        _add_set(tu)
        tu.set_defaults(func=_cmd_train_unified)

    td = tsub.add_parser("distill", help="stage 2: BC warm-up then DAgger into one student")
    td.add_argument("--clips", nargs="*", help="default: the paper's six clips")
    td.add_argument("--expert", action="append", default=[], metavar="CLIP=CHECKPOINT")
    td.add_argument(
        "--experts-dir", default=str(SHIPPED_EXPERTS), help="default: the shipped experts"
    )
    td.add_argument("--dagger-ratio", type=float, help="share of student-driven envs, in [0, 1]")
    td.add_argument("--preset", default="cpu", help="cpu | paper | smoke")
    td.add_argument("--run")
    td.add_argument("--resume", action="store_true", help="continue the run in --run")
    td.add_argument(
        "--init",
        type=checkpoint_arg,
        help="warm start: the student begins as this policy's actor (weights and normaliser), "
        "e.g. a released unified policy after some of its experts improved; with --set "
        "warmup_iterations=0 it is student-driven from the first iteration",
    )
    _add_set(td, "e.g. --set lr=1e-4 --set env.start_prob=0.5")
    td.set_defaults(func=_cmd_train_distill)

    pl = sub.add_parser("pipeline", help="stages 1-3 and the baseline, then Table 1")
    pl.add_argument(
        "--preset",
        default="robust",
        help="robust (default) | cpu | paper | smoke | accad31 | accad31_leave_out | accad81 | "
        "accad81_leave_out (these two with POLYMIMIC_DATA=data/accad_female1_all)",
    )
    pl.add_argument("--seeds", type=int, default=1)
    pl.add_argument(
        "--dagger-ratios", help="comma-separated, e.g. 0,0.25,0.5,0.75,1 (default: the preset's)"
    )
    pl.add_argument("--out", default="results", help="Table 1's folder (default: ./results)")
    pl.add_argument("--runs", default="runs/pipeline")
    pl.add_argument(
        "--experts-dir",
        nargs="+",
        default=[str(SHIPPED_EXPERTS)],
        help="folders of <clip>.pt experts, searched in order, then OUT/experts (default: the "
        "shipped experts); a clip with none gets its expert trained",
    )
    pl.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="trainings at once, each in its own process with cpu_count/jobs threads",
    )
    pl.add_argument("--threads", type=int, default=0, help="threads per training (0: auto)")
    _add_set(pl, "e.g. --set distill.lr=1e-4 --set finetune.ppo.actor_lr=1e-5")
    pl.set_defaults(func=_cmd_pipeline)

    c = sub.add_parser("config", help="every config field with its type, default and range")
    c.add_argument("kind", choices=["train", "distill", "pipeline"], nargs="?", default="train")
    c.add_argument("--preset", default="cpu", help="show this preset's values")
    _add_set(c)
    c.add_argument("--json", action="store_true", help="the resolved config as JSON")
    c.set_defaults(func=_cmd_config)

    e = sub.add_parser("eval", help="evaluate a checkpoint: per-clip gt_err and success")
    e.add_argument(
        "--checkpoint",
        required=True,
        type=checkpoint_arg,
        help="a checkpoint file or a released model's name (`polymimic models`)",
    )
    e.add_argument("--clips", nargs="*", help="clip names (default: the checkpoint's clips)")
    e.add_argument("--out", help="output prefix for .json/.csv (default: ./<checkpoint name>.eval)")
    e.add_argument("--json", action="store_true")
    e.add_argument(
        "--backend",
        choices=["cpu", "warp"],
        help="physics to evaluate on (default: the checkpoint's; cpu runs anywhere)",
    )
    e.add_argument(
        "--trials",
        type=int,
        help="also run each clip N times under seeded perturbations (robust success)",
    )
    e.add_argument("--trial-seed", type=int, help="seed of the trials' perturbations (default 0)")
    e.add_argument("--pushes", action="store_true", help="push the perturbed trials too")
    _add_set(e, "of the perturbed evaluation, e.g. --set perturb.height_offset_m=0.005")
    e.set_defaults(func=_cmd_eval)

    d = sub.add_parser("demo", help="evaluate the committed unified policy and render each clip")
    d.add_argument(
        "--checkpoint",
        type=checkpoint_arg,
        help="a checkpoint file or released model (default: Table 1's best unified policy)",
    )
    d.add_argument(
        "--clips", nargs="+", help="clip names or groups to show (default: the policy's clips)"
    )
    d.add_argument("--out", default="demo", help="video folder (default: ./demo)")
    d.add_argument("--seconds", type=float, default=3.0, help="video length per clip")
    d.add_argument("--width", type=int, default=320)
    d.add_argument("--height", type=int, default=180)
    d.set_defaults(func=_cmd_demo)

    ms = sub.add_parser("models", help="the released models shipped in the package")
    ms.add_argument("--json", action="store_true")
    ms.set_defaults(func=_cmd_models)

    p = sub.add_parser("plot", help="training curves of run folders as PNG")
    p.add_argument("runs", nargs="+", help="run folders (with metrics.csv)")
    p.add_argument("--out", default="curves.png")
    p.add_argument("--x", default="iteration", choices=["iteration", "samples", "wall_s"])
    p.set_defaults(func=_cmd_plot)
