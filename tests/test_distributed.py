"""Two-process data-parallel PPO on CPU (gloo): both ranks hold identical weights."""

import subprocess
import sys
from pathlib import Path

import torch

WORKER = Path(__file__).parent / "helpers" / "dp_worker.py"


def test_two_rank_torchrun_keeps_weights_identical(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        str(WORKER),
        str(tmp_path),
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    a = torch.load(tmp_path / "rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert int(a["world_size"]) == 2 and bool(a["changed"])  # an update happened
    assert int(a["samples"]) == 2 * 2 * 8 * 4  # iterations x ranks x envs x horizon
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k  # weights and normaliser statistics
    # only rank 0 wrote the run folder
    assert (tmp_path / "run" / "checkpoints" / "last.pt").is_file()
