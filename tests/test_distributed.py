"""Two-process data-parallel PPO and distillation on CPU (gloo): both ranks hold identical
weights."""

import subprocess
import sys
from pathlib import Path

import torch

WORKER = Path(__file__).parent / "helpers" / "dp_worker.py"
DISTILL_WORKER = Path(__file__).parent / "helpers" / "dp_distill_worker.py"


def _torchrun(worker: Path, out: Path) -> None:
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        str(worker),
        str(out),
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]


def test_two_rank_torchrun_keeps_weights_identical(tmp_path):
    _torchrun(WORKER, tmp_path)
    a = torch.load(tmp_path / "rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert int(a["world_size"]) == 2 and bool(a["changed"])  # an update happened
    assert int(a["samples"]) == 2 * 2 * 8 * 4  # iterations x ranks x envs x horizon
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k  # weights and normaliser statistics
    # only rank 0 wrote the run folder
    assert (tmp_path / "run" / "checkpoints" / "last.pt").is_file()


def test_two_rank_distillation_keeps_student_identical(tmp_path):
    from polymimic.learn.config import make_config
    from polymimic.learn.train import PPOTrainer

    (tmp_path / "experts").mkdir()
    for clip in ("walk", "swing"):
        run = tmp_path / "e" / clip
        PPOTrainer(make_config("tiny", clips=(clip,)), run, show_progress=False).train()
        (tmp_path / "experts" / f"{clip}.pt").write_bytes(
            (run / "checkpoints/best.pt").read_bytes()
        )
    _torchrun(DISTILL_WORKER, tmp_path)
    a = torch.load(tmp_path / "rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert int(a["world_size"]) == 2 and bool(a["changed"])
    assert int(a["samples"]) == 2 * 2 * 8 * 4  # iterations x ranks x envs x horizon
    assert int(a["data_n"]) == 2 * 8 * 4  # each rank aggregates only its own rollouts
    for k in a:
        if k != "data_n":
            assert torch.equal(a[k], b[k]), k  # weights and normaliser statistics
    assert (tmp_path / "run" / "checkpoints" / "last.pt").is_file()
