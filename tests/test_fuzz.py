"""Fuzz: a seeded corpus of malformed BVH, AMASS npz, clip files and configs (made at test time
from the shipped files, see tests/helpers/fuzz_corpus.py) through the importers and loaders.

Every case must end in a one-line UserError naming its input, or in a valid result, within its
time budget (a signal alarm) and under an address-space limit (RLIMIT_AS of the worker process).
The slower CLI-level variant (one `polymimic` process per case) is benchmarks/fuzz_cli.py.
"""

from __future__ import annotations

import collections
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).parents[1]
WORKER = ROOT / "tests" / "helpers" / "fuzz_corpus.py"
PASSING = ("refused", "accepted")
MAX_RESTARTS = 20  # a worker that dies inside a case is restarted after it


def run_corpus(
    out: Path, timeout_s: float = 240.0, package_root: Path = ROOT
) -> tuple[int, list[dict]]:
    """Run the whole corpus in worker processes -> (number of cases, one result per case).

    ``package_root``: the folder whose ``polymimic`` is tested (another checkout, to compare)."""
    env = {**os.environ, "PYTHONPATH": str(package_root)}
    start, results, total = 0, [], None
    deadline = time.monotonic() + timeout_s
    for _ in range(MAX_RESTARTS + 1):
        cmd = [sys.executable, str(WORKER), str(out), "--start", str(start)]
        left = max(1.0, deadline - time.monotonic())
        try:
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=left)
            stderr = proc.stderr
        except subprocess.TimeoutExpired as e:
            stderr = e.stderr or ""
        lines = [json.loads(ln) for ln in out.read_text().splitlines() if ln.strip()]
        total = next((ln["cases"] for ln in lines if "cases" in ln), total)
        results = [ln for ln in lines if "outcome" in ln]
        started = [ln["start"] for ln in lines if "start" in ln]
        done = {r["i"] for r in results}
        if total is not None and len(done) == total:
            return total, sorted(results, key=lambda r: r["i"])
        dead = started[-1] if started and started[-1] not in done else None
        if dead is None:  # the worker failed outside any case
            raise AssertionError(f"fuzz worker failed: {stderr[-2000:]}")
        with out.open("a") as f:
            tail = stderr.strip().splitlines()[-1:] or [""]
            died = {"i": dead, "kind": "?", "mutation": "?", "outcome": "died", "detail": tail[0]}
            f.write(json.dumps(died) + "\n")
        start = dead + 1
        if time.monotonic() > deadline:
            break
    raise AssertionError(f"fuzz corpus did not finish: {len(results)} of {total} cases ran")


def summarize(results: list[dict]) -> dict:
    """kind -> outcome -> count."""
    table: dict = collections.defaultdict(collections.Counter)
    for r in results:
        table[r["kind"]][r["outcome"]] += 1
    return {k: dict(v) for k, v in sorted(table.items())}


def test_fuzz_corpus(tmp_path):
    t0 = time.perf_counter()
    total, results = run_corpus(tmp_path / "results.jsonl")
    seconds = time.perf_counter() - t0
    table = summarize(results)
    print(f"\nfuzz: {total} cases in {seconds:.1f} s")
    for kind, outcomes in table.items():
        print(f"  {kind:<7} {sum(outcomes.values()):>4}  {outcomes}")
    assert total >= 800
    assert {"bvh", "npz", "clip", "set", "config"} <= set(table)
    assert all(table[k].get("refused", 0) > 0 for k in table)  # the corpus reaches the checks
    failures = [r for r in results if r["outcome"] not in PASSING]
    shown = "\n".join(
        f"  #{r['i']} {r['kind']}/{r['mutation']}: {r['outcome']} {r['detail'][:160]}"
        for r in failures[:40]
    )
    assert not failures, f"{len(failures)} of {total} cases failed:\n{shown}"
    slow = max(results, key=lambda r: r.get("seconds", 0))
    assert slow["seconds"] < 10, slow
