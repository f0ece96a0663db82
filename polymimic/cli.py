"""The one `polymimic` command. Each subcommand imports its machinery lazily."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from polymimic.errors import UserError


def _cmd_humanoid(args) -> None:
    from polymimic.humanoid import build_mjcf

    text = build_mjcf(timestep=args.timestep)
    if args.out in (None, "-"):
        sys.stdout.write(text)
        return
    from polymimic.utils import atomic_write, check_output_file

    check_output_file(args.out)
    atomic_write(Path(args.out), lambda tmp: Path(tmp).write_text(text))
    print(f"wrote {args.out}")


def _cmd_motions_list(args) -> None:
    from polymimic.dataset import clips_dir, load_spec
    from polymimic.motion.clip import ClipError, load_clip

    rows = []
    for spec in load_spec()[0]:
        path = clips_dir() / f"{spec.name}.npz"
        row = {"name": spec.name, "source": str(spec.source.name), "frames": None, "seconds": None}
        if spec.start_s is not None or spec.end_s is not None:
            row["crop_s"] = [spec.start_s, spec.end_s]
        try:
            clip = load_clip(path)
            row.update(frames=clip.num_frames, seconds=round(clip.duration, 3), fps=clip.fps)
        except ClipError:
            row["status"] = "not imported"
        rows.append(row)
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'name':<15} {'frames':>6} {'seconds':>8}  source")
    for r in rows:
        frames = r["frames"] if r["frames"] is not None else "-"
        secs = f"{r['seconds']:.2f}" if r["seconds"] is not None else "-"
        crop = f"  (crop {r['crop_s'][0]}-{r['crop_s'][1]} s)" if "crop_s" in r else ""
        print(f"{r['name']:<15} {frames:>6} {secs:>8}  {r['source']}{crop}")


def _cmd_motions_import(args) -> None:
    from polymimic.dataset import import_dir
    from polymimic.motion.importer import import_paths, import_shipped
    from polymimic.utils import check_output_dir, remove_stale_tmp

    if args.out or not args.sources:  # before any retarget; then a killed import's leftovers
        remove_stale_tmp(check_output_dir(args.out or import_dir()))
    if not args.sources:
        written = import_shipped(out_dir=Path(args.out) if args.out else import_dir())
    else:
        if not args.out:
            raise UserError("--out DIR is required when importing your own files")
        written = import_paths([Path(s) for s in args.sources], Path(args.out), fps=args.fps)
    for path in written:
        print(f"wrote {path}")


def _cmd_motions_export(args) -> None:
    from polymimic.dataset import resolve_clip
    from polymimic.motion.amass import export_amass
    from polymimic.motion.clip import load_clip

    clip = load_clip(resolve_clip(args.clip))
    out = Path(args.out) if args.out else Path(f"{clip.name}_amass.npz")
    export_amass(clip, out)
    print(f"wrote {out}")


def _cmd_motions_check(args) -> None:
    from polymimic.motion.quality import check_shipped, format_table

    rows = check_shipped(names=args.clips or None)
    print(json.dumps(rows, indent=2) if args.json else format_table(rows))
    if not all(r["ok"] for r in rows):
        sys.exit(1)


def _cmd_motions_render(args) -> None:
    from polymimic.dataset import resolve_clip
    from polymimic.motion.clip import load_clip
    from polymimic.utils import check_output_file
    from polymimic.viz.render import render_reference

    clip = load_clip(resolve_clip(args.clip))
    out = check_output_file(args.out or f"{clip.name}.mp4")
    info = render_reference(clip, out, width=args.width, height=args.height, seconds=args.seconds)
    print(f"wrote {out}: {info}")


def _cmd_env_check(args) -> None:
    from polymimic.env.check import run_check

    result = run_check(clip=args.clip, agent=args.agent, seed=args.seed)
    print(json.dumps(result, indent=2) if args.json else result["text"])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="polymimic", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    h = sub.add_parser("humanoid", help="write the SMPL humanoid MJCF")
    h.add_argument("--out", help="output .xml (default: stdout)")
    h.add_argument("--timestep", type=float, default=1.0 / 120.0)
    h.set_defaults(func=_cmd_humanoid)

    m = sub.add_parser("motions", help="import, list, check, export and render motion clips")
    msub = m.add_subparsers(dest="motions_command", required=True)
    ml = msub.add_parser("list", help="the shipped clips")
    ml.add_argument("--json", action="store_true")
    ml.set_defaults(func=_cmd_motions_list)
    mi = msub.add_parser("import", help="import BVH / AMASS npz files (default: the shipped set)")
    mi.add_argument("sources", nargs="*", help="files or folders (.bvh, .npz)")
    mi.add_argument(
        "--out",
        help="output folder (default for the spec's clips: $POLYMIMIC_DATA/clips, else ./clips)",
    )
    mi.add_argument("--fps", type=float, default=30.0, help="output frame rate")
    mi.set_defaults(func=_cmd_motions_import)
    me = msub.add_parser("export", help="write a clip as an AMASS-style npz")
    me.add_argument("clip", help="clip name or .npz path")
    me.add_argument("--format", choices=["amass"], default="amass")
    me.add_argument("--out")
    me.set_defaults(func=_cmd_motions_export)
    mc = msub.add_parser("check", help="measure each shipped clip against its source")
    mc.add_argument("clips", nargs="*")
    mc.add_argument("--json", action="store_true")
    mc.set_defaults(func=_cmd_motions_check)
    mr = msub.add_parser("render", help="render a clip's kinematic reference to video (headless)")
    mr.add_argument("clip")
    mr.add_argument("--out")
    mr.add_argument("--width", type=int, default=640)
    mr.add_argument("--height", type=int, default=360)
    mr.add_argument("--seconds", type=float, default=None, help="render only the first seconds")
    mr.set_defaults(func=_cmd_motions_render)

    e = sub.add_parser("env", help="tracking environment tools")
    esub = e.add_subparsers(dest="env_command", required=True)
    ec = esub.add_parser("check", help="run one episode and print reward terms and gt_err")
    ec.add_argument("--clip", default="walk")
    ec.add_argument("--agent", choices=["zero", "random", "reference"], default="zero")
    ec.add_argument("--seed", type=int, default=0)
    ec.add_argument("--json", action="store_true")
    ec.set_defaults(func=_cmd_env_check)

    from polymimic import cli_train

    cli_train.add_commands(sub)
    from polymimic import cli_viz

    cli_viz.add_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except UserError as e:
        print(f"polymimic: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("polymimic: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
