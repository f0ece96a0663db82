"""Importer throughput: frames per second and ms per frame of ``import_bvh`` on given takes.

Each take is imported ``--repeats`` times; reported are the median CPU time (time.process_time,
this process only) and wall time per frame, the frames per second they make, the fit's step
counts, and the result's quality figures (:func:`polymimic.motion.quality.check_clip` against
the scaled source, as ``polymimic motions check`` computes them). The machine may be shared
with other jobs: compare only figures of one run. ``--baseline FILE`` times another version of
``polymimic/motion/retarget.py`` (e.g. an older commit's) in the same run, alternating with
this one, and prints the speed-up per take.

    python benchmarks/importer_throughput.py        # walk, crawl (as shipped), crouch to lie
    python benchmarks/importer_throughput.py --takes Female1_A03_SwingT2.bvh --repeats 5
    git show 8d68b0b:polymimic/motion/retarget.py > /tmp/retarget_before.py
    python benchmarks/importer_throughput.py --baseline /tmp/retarget_before.py --repeats 3

A take is FILE or FILE:START:END (seconds, either may be empty): a path, or a file name in the
shipped raw folder.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import mujoco
import torch
from _machine import cpu_name  # benchmarks/, the script's folder

import polymimic.motion.bvh as bvh
from polymimic import humanoid
from polymimic.dataset import SHIPPED_DATA
from polymimic.motion.quality import check_clip, source_for

RAW = SHIPPED_DATA / "raw" / "accad_female1"
TAKES = [
    "Female1_B03_Walk1.bvh",  # walking: feet planted in turn
    "Female1_A11_CrawlForward.bvh:0:5",  # crawling: hands and knees on the floor (as shipped)
    "Female1_A08_CrouchToLie.bvh",  # crouching, then lying on the floor
]
FIGURES = {  # check_clip key: column
    "penetration_cm": "pen cm",
    "skate_cm_s": "skate",
    "source_skate_cm_s": "src skate",
    "plant_height_cm": "plant h",
    "kp_feet_cm": "kp feet",
    "kp_hands_cm": "kp hands",
    "kp_head_cm": "kp head",
    "max_jump_deg": "jump deg",
}


def parse_take(text: str) -> tuple[Path, float | None, float | None]:
    name, *crop = text.split(":")
    if len(crop) not in (0, 2):
        raise SystemExit(f"take {text!r}: expected FILE or FILE:START:END")
    path = Path(name) if Path(name).exists() else RAW / name
    if not path.is_file():
        raise SystemExit(f"take {text!r}: no file {path}")
    start, end = (float(c) if c else None for c in (crop or ["", ""]))
    return path, start, end


def load_retarget(path: str):
    """The ``retarget`` function of another version of retarget.py."""
    spec = importlib.util.spec_from_file_location("retarget_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module.retarget


def machine_line() -> str:
    cpu = cpu_name()
    return (
        f"machine: {platform.platform()}; {cpu}; {os.cpu_count()} CPUs; load average "
        f"{os.getloadavg()[0]:.2f} at start; python {platform.python_version()}, torch "
        f"{torch.__version__}, mujoco {mujoco.__version__}"
    )


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--takes", nargs="+", default=TAKES, help="FILE or FILE:START:END")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--baseline", help="another retarget.py to time against, alternating")
    args = p.parse_args(argv)

    print(machine_line())
    given = sys.argv[1:] if argv is None else argv
    print("command: python " + " ".join([sys.argv[0], *given]))
    print(
        f"measured: polymimic.motion.bvh.import_bvh (read, crop, retarget, clip), {args.repeats} "
        "repeats per take and version, medians; CPU: time.process_time of this process"
    )
    versions = {"this": bvh.retarget}
    if args.baseline:
        versions = {"baseline": load_retarget(args.baseline), **versions}
    model = humanoid.load_model()
    takes = [parse_take(t) for t in args.takes]
    cpu = {(v, t): [] for v in versions for t in args.takes}
    wall = {(v, t): [] for v in versions for t in args.takes}
    rows, fits = {}, {}
    try:
        for rep in range(args.repeats):
            order = list(versions) if rep % 2 == 0 else list(versions)[::-1]
            for text, (path, start, end) in zip(args.takes, takes, strict=True):
                for version in order:
                    bvh.retarget = versions[version]
                    c0, w0 = time.process_time(), time.perf_counter()
                    clip = bvh.import_bvh(path, fps=args.fps, start_s=start, end_s=end)
                    c, w = time.process_time() - c0, time.perf_counter() - w0
                    cpu[(version, text)].append(c * 1e3 / clip.num_frames)
                    wall[(version, text)].append(w * 1e3 / clip.num_frames)
                    if rep == 0:
                        scaled = source_for(path, args.fps, start, end)
                        rows[(version, text)] = check_clip(clip, scaled, model)
                        fits[(version, text)] = clip.meta["retarget"]["fit"]
    finally:
        bvh.retarget = versions["this"]

    head = ["take", "frames", "version", "cpu ms/f", "wall ms/f", "frames/s", "steps"]
    table = [head + list(FIGURES.values()) + ["ok"]]
    for text in args.takes:
        for version in versions:
            c = statistics.median(cpu[(version, text)])
            w = statistics.median(wall[(version, text)])
            row, fit = rows[(version, text)], fits[(version, text)]
            steps = f"{fit['steps']}+{fit['rejected_steps']}"
            table.append(
                [text, str(row["frames"]), version, f"{c:.2f}", f"{w:.2f}", f"{1e3 / c:.0f}", steps]
                + [f"{row[k]:.3f}" for k in FIGURES]
                + [str(row["ok"])]
            )
    widths = [max(len(r[i]) for r in table) for i in range(len(head) + len(FIGURES) + 1)]
    for k, r in enumerate(table):
        cells = zip(r, widths, strict=True)
        print("  ".join(c.ljust(wd) if i == 0 else c.rjust(wd) for i, (c, wd) in enumerate(cells)))
        if k == 0:
            print("  ".join("-" * wd for wd in widths))
    print("frames/s: per CPU second; steps: accepted + rejected Levenberg-Marquardt steps")
    if args.baseline:
        for text in args.takes:
            ratio = [
                statistics.median(m[("baseline", text)]) / statistics.median(m[("this", text)])
                for m in (cpu, wall)
            ]
            print(f"speed-up {text}: {ratio[0]:.1f}x CPU, {ratio[1]:.1f}x wall per frame")


if __name__ == "__main__":
    main()
