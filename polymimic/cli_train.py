"""Training and evaluation subcommands (stage 1-3 and the shared evaluator)."""

from __future__ import annotations

import json
from pathlib import Path


def _check_clips(names) -> list[str]:
    from polymimic.dataset import resolve_clip

    for n in names:
        resolve_clip(n)  # raises a one-line UserError for unknown / missing clips
    return list(names)


def _cmd_train_expert(args) -> None:
    from polymimic.learn.config import make_config
    from polymimic.learn.train import PPOTrainer

    run = Path(args.run or f"runs/expert_{args.clip}")
    if args.resume:
        trainer = PPOTrainer(None, run, resume=True)
    else:
        cfg = make_config(args.preset, args.set, clips=tuple(_check_clips([args.clip])))
        if args.seed is not None:
            cfg.seed = args.seed
        trainer = PPOTrainer(cfg, run, kind="expert")
    summary = trainer.train()
    print(json.dumps(summary, indent=2))


def _cmd_eval(args) -> None:
    from polymimic.eval.evaluate import evaluate_checkpoint, format_results

    clips = _check_clips(args.clips) if args.clips else None
    results = evaluate_checkpoint(args.checkpoint, clips=clips)
    out = Path(args.out) if args.out else Path(args.checkpoint).with_suffix(".eval")
    from polymimic.eval.evaluate import write_results

    paths = write_results(results, out)
    print(json.dumps(results, indent=2) if args.json else format_results(results))
    if not args.json:
        print(f"wrote {', '.join(str(p) for p in paths)}")


def _cmd_plot(args) -> None:
    from polymimic.eval.plots import plot_runs

    out = plot_runs(args.runs, args.out, x=args.x)
    print(f"wrote {out}")


def add_commands(sub) -> None:
    t = sub.add_parser("train", help="train policies (stage 1 experts, stage 2/3 unified)")
    tsub = t.add_subparsers(dest="train_command", required=True)
    te = tsub.add_parser("expert", help="stage 1: a PPO tracking expert for one clip")
    te.add_argument("--clip", default="walk")
    te.add_argument("--preset", default="cpu", help="cpu | paper | tiny")
    te.add_argument("--run", help="run folder (default runs/expert_<clip>)")
    te.add_argument("--resume", action="store_true", help="continue the run in --run")
    te.add_argument("--seed", type=int)
    te.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config field, e.g. --set ppo.actor_lr=1e-4")  # fmt: skip
    te.set_defaults(func=_cmd_train_expert)

    e = sub.add_parser("eval", help="evaluate a checkpoint: per-clip gt_err and success")
    e.add_argument("--checkpoint", required=True)
    e.add_argument("--clips", nargs="*", help="clip names (default: the checkpoint's clips)")
    e.add_argument("--out", help="output prefix for .json/.csv (default: beside the checkpoint)")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=_cmd_eval)

    p = sub.add_parser("plot", help="training curves of run folders as PNG")
    p.add_argument("runs", nargs="+", help="run folders (with metrics.csv)")
    p.add_argument("--out", default="curves.png")
    p.add_argument("--x", default="iteration", choices=["iteration", "samples", "wall_s"])
    p.set_defaults(func=_cmd_plot)
