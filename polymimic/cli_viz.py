"""See it and ship it: `polymimic render`, `polymimic view` and `polymimic export onnx`."""

from __future__ import annotations

import json
from pathlib import Path

from polymimic.cli_train import checkpoint_arg
from polymimic.errors import UserError
from polymimic.utils import check_output_dir, check_output_file

DEFAULT_HOST = "127.0.0.1"  # the viewer serves this machine only unless --host says otherwise
DEFAULT_PORT = 8080


def _cmd_render(args) -> None:
    from polymimic.viz.rollout import as_clip, load_policy, render_policy

    if args.out:
        check_output_file(args.out)
    policy = load_policy(args.checkpoint)
    clip = as_clip(args.clip or policy.clips[0])
    out = Path(args.out) if args.out else check_output_file(f"{clip.name}.mp4")
    info = render_policy(
        policy, clip, out, seconds=args.seconds, width=args.width, height=args.height
    )
    if args.json:
        print(json.dumps(info, indent=2))
        return
    ok = "yes" if info["success"] else "no"
    print(
        f"wrote {out}: {info['frames']} frames, {info['seconds']:.2f} s at {info['fps']:g} fps, "
        f"{info['width']}x{info['height']}, {info['bytes']} bytes; gt_err mean "
        f"{info['gt_err_mean']:.4f} m, max {info['gt_err_max']:.4f} m, success {ok}"
    )


def _cmd_view(args) -> None:
    from polymimic.viz.viewer import start_viewer

    if args.port is not None and not 0 <= args.port <= 65535:
        raise UserError(f"--port must be in [0, 65535], got {args.port}")
    try:
        import viser  # noqa: F401
    except ImportError:
        raise UserError("the viewer needs viser: pip install viser") from None
    start_viewer(
        checkpoint=args.checkpoint,
        clips=args.clip or None,
        host=args.host,
        port=args.port,
        block=True,
        play=args.play,
    )


def _cmd_export_onnx(args) -> None:
    from polymimic.export.onnx import check_onnx, export_onnx

    info = export_onnx(args.checkpoint, check_output_dir(args.out, "--out"))
    print(f"wrote {info['onnx']} ({info['bytes']} bytes) and {info['metadata']}")
    if args.check:
        result = check_onnx(info["onnx"], args.checkpoint, steps=args.steps, clip=args.clip)
        print(json.dumps(result, indent=2))
        if not result["passed"]:
            raise UserError(
                f"ONNX check failed: max abs action difference {result['max_abs_diff']:.3g} "
                f"over {result['steps']} steps (tolerance {result['tolerance']:g})"
            )


def add_commands(sub) -> None:
    r = sub.add_parser(
        "render", help="render a policy rollout with its reference ghost to mp4 (headless)"
    )
    r.add_argument("--checkpoint", required=True, type=checkpoint_arg)
    r.add_argument("--clip", help="clip name or .npz path (default: the checkpoint's first clip)")
    r.add_argument("--out", help="output .mp4 (default: <clip>.mp4)")
    r.add_argument("--seconds", type=float, help="only the first seconds of the clip")
    r.add_argument("--width", type=int, default=640)
    r.add_argument("--height", type=int, default=360)
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=_cmd_render)

    v = sub.add_parser("view", help="web viewer: play, pause and scrub clips and rollouts")
    v.add_argument(
        "--checkpoint", type=checkpoint_arg, help="also show this policy's rollouts and gt_err"
    )
    v.add_argument(
        "--clip",
        nargs="*",
        default=[],
        help="clip names or .npz paths (default: the checkpoint's clips, else all)",
    )
    v.add_argument(
        "--host",
        default=DEFAULT_HOST,
        help=f"address to serve on (default {DEFAULT_HOST}: this machine only)",
    )
    v.add_argument("--port", type=int, default=DEFAULT_PORT)
    v.add_argument("--play", action="store_true", help="start playing at once")
    v.set_defaults(func=_cmd_view)

    e = sub.add_parser("export", help="export a policy for use outside polymimic")
    esub = e.add_subparsers(dest="export_command", required=True)
    eo = esub.add_parser("onnx", help="actor + observation normaliser as one ONNX file + JSON")
    eo.add_argument("--checkpoint", required=True, type=checkpoint_arg)
    eo.add_argument("--out", default=".", help="output folder (default: the current directory)")
    eo.add_argument(
        "--check",
        action="store_true",
        help="then drive the humanoid with onnxruntime and compare with torch",
    )
    eo.add_argument("--steps", type=int, default=100, help="control steps of --check")
    eo.add_argument("--clip", help="clip for --check (default: the checkpoint's first clip)")
    eo.set_defaults(func=_cmd_export_onnx)
