"""CLI-level fuzz: the cases of tests/helpers/fuzz_corpus.py, each as one `polymimic` process in a
fresh empty working directory, classified by what a user sees.

    one_line_exit_2  exit 2 and one stderr line "polymimic: error: ..."
    accepted         exit 0
    internal_error   exit 1 and the top level's one line "polymimic: internal error: ..."
    traceback        a Python traceback on stderr
    hang             still running after --timeout seconds (killed)
    other            anything else (its exit code and first stderr line are recorded)

Commands: bvh and npz files -> `polymimic motions import FILE --out out`; clip files ->
`polymimic motions export FILE --out out.npz`; --set strings -> `polymimic config train|distill
--set S --json`. The config-dict cases have no command line and are skipped, as are --set
strings that an argv cannot hold (a NUL byte). tests/test_fuzz.py runs the same corpus through
the Python entry points in seconds; this takes about 3 s per case (a Python start each):

    python benchmarks/fuzz_cli.py --every 10 --jobs 2       # a tenth of the corpus
    python benchmarks/fuzz_cli.py --kinds bvh npz --out fuzz_cli.json

Measured with ``--every 25 --jobs 2`` (49 cases; 2 shared CPUs, 170 s), and the same cases
against the code before the bounded parsers (``--package`` at a checkout of 7354e3f, 248 s):

    kind  cases  now                              before
    bvh   22     18 one_line_exit_2, 4 accepted   14 one line, 7 accepted, 1 traceback (Cholesky)
    clip   8      6 one_line_exit_2, 2 accepted    3 one line, 3 accepted, 2 tracebacks (BadZipFile)
    npz   10      9 one_line_exit_2, 1 accepted    4 one line, 2 accepted, 4 tracebacks (BadZipFile)
    set    9      7 one_line_exit_2, 2 accepted    7 one line, 2 accepted
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests" / "helpers")]

import fuzz_corpus  # noqa: E402  (a test helper, found from the line above)

CLI_KINDS = ("bvh", "npz", "clip", "set")


def command(case: fuzz_corpus.Case, cwd: Path) -> list[str] | None:
    """The argv that feeds ``case`` to the CLI (its file written into ``cwd``), or None."""
    cli = [sys.executable, "-m", "polymimic.cli"]
    if case.kind in fuzz_corpus.FILE_SUFFIX:
        path = cwd / f"case{fuzz_corpus.FILE_SUFFIX[case.kind]}"
        path.write_bytes(case.data)
        if case.kind == "clip":
            return cli + ["motions", "export", path.name, "--out", "out.npz"]
        return cli + ["motions", "import", path.name, "--out", "out"]
    if case.kind == "set" and not any("\x00" in s for s in case.data):
        return cli + ["config", case.target] + [a for s in case.data for a in ("--set", s)]
    return None


def classify(rc: int | None, stderr: str) -> str:
    lines = stderr.strip().splitlines()
    if rc is None:
        return "hang"
    if "Traceback (most recent call last)" in stderr:
        return "traceback"
    if rc == 0:
        return "accepted"
    if rc == 2 and len(lines) == 1 and lines[0].startswith("polymimic: error: "):
        return "one_line_exit_2"
    if rc == 1 and len(lines) == 1 and lines[0].startswith("polymimic: internal error: "):
        return "internal_error"
    return "other"


def run_one(i: int, case: fuzz_corpus.Case, timeout: float, package: Path) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        argv = command(case, Path(tmp))
        if argv is None:
            return {"i": i, "kind": case.kind, "mutation": case.mutation, "class": "skipped"}
        env = {**os.environ, "PYTHONPATH": str(package), "OMP_NUM_THREADS": "1"}
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(
                argv, cwd=tmp, env=env, capture_output=True, text=True, timeout=timeout
            )
            rc, stderr = proc.returncode, proc.stderr
        except subprocess.TimeoutExpired:
            rc, stderr = None, ""
        last = (stderr.strip().splitlines() or [""])[-1]
        return {
            "i": i,
            "kind": case.kind,
            "mutation": case.mutation,
            "class": classify(rc, stderr),
            "rc": rc,
            "stderr": last.replace(tmp, ".")[:200],
            "seconds": round(time.perf_counter() - t0, 2),
        }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--every", type=int, default=1, help="run every n-th case of the corpus")
    ap.add_argument("--kinds", nargs="*", default=list(CLI_KINDS), choices=CLI_KINDS)
    ap.add_argument("--jobs", type=int, default=2, help="processes at once")
    ap.add_argument("--timeout", type=float, default=120.0, help="s per case before 'hang'")
    ap.add_argument("--seed", type=int, default=fuzz_corpus.SEED)
    ap.add_argument("--out", help="write every case's result here (JSON)")
    ap.add_argument(
        "--package", default=str(ROOT), help="folder whose polymimic the CLI runs (to compare)"
    )
    args = ap.parse_args()

    corpus = fuzz_corpus.corpus(args.seed)
    picked = [(i, c) for i, c in enumerate(corpus) if c.kind in args.kinds][:: args.every]
    print(f"{len(picked)} of {len(corpus)} cases, {args.jobs} at once, on {platform.node()} "
          f"({os.cpu_count()} CPUs), python {platform.python_version()}")  # fmt: skip
    t0 = time.perf_counter()
    with ThreadPoolExecutor(args.jobs) as pool:
        results = list(pool.map(lambda ic: run_one(*ic, args.timeout, args.package), picked))
    table: dict = collections.defaultdict(collections.Counter)
    for r in results:
        table[r["kind"]][r["class"]] += 1
    print(f"done in {time.perf_counter() - t0:.0f} s")
    for kind, counts in sorted(table.items()):
        print(f"  {kind:<5} {sum(counts.values()):>4}  {dict(counts.most_common())}")
    bad = [r for r in results if r["class"] in ("traceback", "hang", "internal_error", "other")]
    for r in bad[:30]:
        print(f"  #{r['i']} {r['kind']}/{r['mutation']}: {r['class']} rc={r['rc']} {r['stderr']}")
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
        print(f"wrote {args.out}")
    cmd = " ".join(["python", "benchmarks/fuzz_cli.py", *sys.argv[1:]])
    print(f"reproduce: {cmd}")


if __name__ == "__main__":
    main()
