"""The one `polymimic` command. Each subcommand imports its machinery lazily."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from polymimic.errors import UserError
from polymimic.utils import atomic_write, check_output_file

DEBUG_FLAG = "--debug"


def _cmd_humanoid(args) -> None:
    from polymimic.humanoid import build_mjcf

    text = build_mjcf(timestep=args.timestep)
    if args.out in (None, "-"):
        sys.stdout.write(text)
        return

    check_output_file(args.out)
    atomic_write(Path(args.out), lambda tmp: Path(tmp).write_text(text))
    print(f"wrote {args.out}")


def _licence_summary(meta: dict) -> str:
    """A clip's licence for `motions list`: its licence field, else the licence named in its
    attribution text ("... licensed under CC BY 3.0 (...)"), else its attribution."""
    if meta.get("licence"):
        return str(meta["licence"])
    text = str(meta.get("attribution") or "")
    if "licensed under " in text:
        return text.split("licensed under ", 1)[1].split(" (", 1)[0].strip(" .")
    return text or "-"


def _clip_row(path: Path, row: dict) -> dict:
    from polymimic.motion.clip import ClipError, load_clip

    try:
        clip = load_clip(path)
    except ClipError:
        row["status"] = "not imported" if not path.exists() else "unreadable"
        return row
    row.update(frames=clip.num_frames, seconds=round(clip.duration, 3), fps=clip.fps)
    row["licence"] = _licence_summary(clip.meta)
    if clip.meta.get("attribution"):
        row["attribution"] = clip.meta["attribution"]
    row.setdefault("source", Path(clip.source).name if clip.source else "-")
    return row


def _cmd_motions_list(args) -> None:
    from polymimic.dataset import clip_file, load_spec
    from polymimic.motion.importer import expand_sources

    rows = []
    if args.paths:
        for path in expand_sources([Path(p) for p in args.paths], (".npz",)):
            rows.append(_clip_row(path, {"name": path.stem, "path": str(path)}))
    else:
        for spec in load_spec()[0]:
            row = {"name": spec.name, "source": str(spec.source.name)}
            if spec.start_s is not None or spec.end_s is not None:
                row["crop_s"] = [spec.start_s, spec.end_s]
            row.update((k, v) for k in ("family", "retarget_note") if (v := getattr(spec, k)))
            rows.append(_clip_row(clip_file(spec), row))
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    width = max([15, *(len(r["name"]) for r in rows)])
    print(f"{'name':<{width}} {'family':<9} {'frames':>6} {'seconds':>8}  {'licence':<12}  source")
    for r in rows:
        frames = r.get("frames", "-")
        secs = f"{r['seconds']:.2f}" if "seconds" in r else "-"
        crop = f"  (crop {r['crop_s'][0]}-{r['crop_s'][1]} s)" if "crop_s" in r else ""
        status = f"  [{r['status']}]" if "status" in r else ""
        licence = r.get("licence", "-")
        print(f"{r['name']:<{width}} {r.get('family', '-'):<9} {frames:>6} {secs:>8}  "
              f"{licence:<12}  {r.get('source', '-')}{crop}{status}")  # fmt: skip
    for r in rows:
        if "retarget_note" in r:
            print(f"{r['name']}: misses a retarget goal, still usable: {r['retarget_note']}")


def _report_included_clips() -> None:
    """One line per included spec folder: its clips are read from there, not imported here."""
    from polymimic.dataset import clip_file, load_spec

    folders: dict = {}
    for spec in load_spec()[0]:
        if spec.included:
            folders.setdefault(spec.home, []).append(clip_file(spec).is_file())
    for home, present in folders.items():
        line = f"{len(present)} clips of an included spec are read from {home}"
        if missing := len(present) - sum(present):
            line += f" ({missing} not imported there: POLYMIMIC_DATA={home.parent} polymimic "
            line += "motions import)"
        print(line)


def _cmd_motions_import(args) -> None:
    from polymimic.dataset import import_dir
    from polymimic.motion.importer import import_paths, import_shipped
    from polymimic.utils import check_output_dir, remove_stale_tmp

    if args.out or not args.sources:  # before any retarget; then a killed import's leftovers
        remove_stale_tmp(check_output_dir(args.out or import_dir()))
    each = {"keep_going": args.keep_going, "progress": True}
    if not args.sources:
        result = import_shipped(out_dir=Path(args.out) if args.out else import_dir(), **each)
    else:
        if not args.out:
            raise UserError("--out DIR is required when importing your own files")
        result = import_paths(
            [Path(s) for s in args.sources], Path(args.out), fps=args.fps, fps_in=args.fps_in,
            up=args.up, licence=args.licence, **each,
        )  # fmt: skip
    for path in result.written:
        print(f"wrote {path}")
    if not args.sources:
        _report_included_clips()
    for _, reason in result.failed:
        print(f"polymimic: failed: {reason}", file=sys.stderr)
    if result.failed:
        raise UserError(
            f"{len(result.failed)} source(s) failed to import (listed above); the other "
            f"sources' {len(result.written)} clip(s) are written"
        )


def _cmd_motions_export(args) -> None:
    from polymimic.dataset import resolve_clip
    from polymimic.motion.amass import export_amass, export_filename
    from polymimic.motion.clip import load_clip

    clip = load_clip(resolve_clip(args.clip))
    name = export_filename(clip.name, args.format)
    out = Path(args.out) if args.out else Path(name)
    if out.is_dir():
        out = out / name
    check_output_file(out)
    export_amass(clip, out, args.format)
    print(f"wrote {out}")


def _cmd_motions_mirror(args) -> None:
    from polymimic.dataset import expand_clips, resolve_clip
    from polymimic.motion.clip import load_clip, save_clip
    from polymimic.motion.mirror import mirror_clip
    from polymimic.utils import check_output_dir

    out = check_output_dir(args.out)
    paths = [resolve_clip(name) for name in expand_clips(args.clips)]  # all refused before work
    for path in paths:
        mirrored = mirror_clip(load_clip(path))
        print(f"wrote {save_clip(mirrored, out / f'{mirrored.name}.npz')}")


def _cmd_motions_check(args) -> None:
    from polymimic.motion.quality import check_paths, format_table

    rows = check_paths(args.targets, fps=args.fps, up=args.up, fps_in=args.fps_in)
    print(json.dumps(rows, indent=2) if args.json else format_table(rows))
    if args.strict and not all(r["ok"] for r in rows):
        sys.exit(1)


def _cmd_motions_render(args) -> None:
    from polymimic.dataset import resolve_clip
    from polymimic.motion.clip import load_clip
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
    p.add_argument(
        DEBUG_FLAG,
        action="store_true",
        help="on any error show Python's traceback (may be given anywhere on the line)",
    )
    sub = p.add_subparsers(dest="command", required=True)

    h = sub.add_parser("humanoid", help="write the SMPL humanoid MJCF")
    h.add_argument("--out", help="output .xml (default: stdout)")
    h.add_argument("--timestep", type=float, default=1.0 / 120.0)
    h.set_defaults(func=_cmd_humanoid)

    m = sub.add_parser("motions", help="import, list, check, export and render motion clips")
    msub = m.add_subparsers(dest="motions_command", required=True)
    ml = msub.add_parser("list", help="the dataset's clips, or the clips in files / folders")
    ml.add_argument("paths", nargs="*", help="clip files or folders (default: the dataset's)")
    ml.add_argument("--json", action="store_true")
    ml.set_defaults(func=_cmd_motions_list)

    def source_options(parser):
        parser.add_argument("--fps", type=float, default=30.0, help="output frame rate")
        parser.add_argument(
            "--fps-in", type=float, default=None,
            help="the source frame rate, for files that store none",
        )  # fmt: skip
        parser.add_argument(
            "--up", choices=["auto", "y", "z"], default="auto",
            help="the source's up axis (auto: the file's up_axis key, else detected)",
        )  # fmt: skip

    mi = msub.add_parser(
        "import", help="import BVH / AMASS npz / SMPL pkl files (default: the shipped set)"
    )
    mi.add_argument("sources", nargs="*", help="files or folders (.bvh, .npz, .pkl)")
    mi.add_argument(
        "--out",
        help="output folder (default for the spec's clips: $POLYMIMIC_DATA/clips, else ./clips)",
    )
    source_options(mi)
    mi.add_argument(
        "--licence", help="the sources' licence / attribution, recorded in each clip's meta"
    )
    mi.add_argument(
        "--keep-going", action="store_true",
        help="write the sources that import and list the ones that fail, then exit 2 "
        "(default: one bad source writes nothing)",
    )  # fmt: skip
    mi.set_defaults(func=_cmd_motions_import)
    mm = msub.add_parser(
        "mirror", help="write the left-right mirror of clips (a data augmentation) as clip files"
    )
    mm.add_argument("clips", nargs="+", help="clip names, groups or .npz paths")
    mm.add_argument("--out", required=True, help="output folder (<name>_mirrored.npz each)")
    mm.set_defaults(func=_cmd_motions_mirror)
    me = msub.add_parser("export", help="write a clip as an AMASS SMPL-H or SMPL-X npz")
    me.add_argument("clip", help="clip name or .npz path")
    me.add_argument(
        "--format", choices=["amass", "amass-smplx"], default="amass",
        help="amass: SMPL-H <clip>_poses.npz; amass-smplx: SMPL-X stage-ii <clip>_stageii.npz",
    )  # fmt: skip
    me.add_argument("--out", help="output file or folder (default: the format's file name)")
    me.set_defaults(func=_cmd_motions_export)
    mc = msub.add_parser(
        "check", help="plausibility and fidelity of clips: names, clip/source files, folders"
    )
    mc.add_argument("targets", nargs="*", help="dataset clip names, files or folders")
    mc.add_argument("--json", action="store_true")
    mc.add_argument("--strict", action="store_true", help="exit 1 if a clip misses a goal")
    source_options(mc)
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
    from polymimic import cli_track

    cli_track.add_commands(sub)
    return p


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def main(argv: list[str] | None = None) -> int:
    """Run one command. Exit codes: 0 done, 2 a UserError (one line), 1 an internal error (one
    line; ``--debug`` shows its traceback), 130 interrupted."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = DEBUG_FLAG in argv
    if debug:  # the hint says "rerun with --debug": accept it after the command too
        argv = [DEBUG_FLAG] + [a for a in argv if a != DEBUG_FLAG]
    try:
        args = build_parser().parse_args(argv)
        args.func(args)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
    except BrokenPipeError:  # e.g. `polymimic motions list | head -1`: the reader is gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # what the shell reports for a process ended by SIGPIPE
    except KeyboardInterrupt:
        print("polymimic: interrupted", file=sys.stderr)
        return 130
    except UserError as e:
        if debug:
            raise
        print(f"polymimic: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except Exception as e:
        if debug:
            raise
        detail = f": {_one_line(e)}" if str(e).strip() else ""
        print(
            f"polymimic: internal error: {type(e).__name__}{detail} "
            f"(rerun with {DEBUG_FLAG} for the traceback)",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
