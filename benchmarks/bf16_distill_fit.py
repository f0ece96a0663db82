"""Does a bf16 student update (``distill.bf16``) fit the experts' labels as well as fp32?

Collects a DAgger dataset the way stage 2 does (accad31's experts label; a quarter of the envs
driven by the released accad31 student, the rest by the experts, with the run's action noise),
plus a held-out set of fresh iterations, then fits the same student from the same state and the
same minibatches in fp32 and in bf16 and prints the held-out action MSE (evaluated in fp32, as
the policy is used) along the way:
  - warm: from the released accad31 student at the end-of-schedule learning rate (3e-5), where
    a precision floor on the fit would show;
  - fresh: a new student at the schedule's first learning rate (3e-4), the early fit.
The fit's seconds per update are printed too (machine-dependent: bf16 is fast only where the CPU
has bf16 instructions).

    python benchmarks/bf16_distill_fit.py [--iterations 40] [--updates 400]
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _distill_variant import variant_config  # noqa: E402
from _machine import cpu_name  # noqa: E402

from polymimic.learn.distill import DistillTrainer  # noqa: E402
from polymimic.policy.loader import build_actor  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "results/accad31/runs/stage2_bc75_dagger25_seed0/config.json"
STUDENT = ROOT / "polymimic/models/unified/accad31.pt"


def heldout_mse(trainer: DistillTrainer, obs: torch.Tensor, act: torch.Tensor) -> float:
    with torch.no_grad():
        return (trainer.student.act(obs)[0] - act).pow(2).mean().item()


def fit(trainer, start_state, lr, bf16, updates, every, heldout) -> tuple[list[float], float]:
    trainer.student.load_state_dict(start_state)
    trainer.opt = torch.optim.Adam(trainer.student.net.parameters(), lr=lr)
    trainer.cfg.lr, trainer.cfg.lr_final_frac = lr, 1.0
    trainer.bf16 = bf16
    torch.manual_seed(0)  # the same minibatches for both precisions
    curve, seconds = [heldout_mse(trainer, *heldout)], 0.0
    for k in range(1, updates // trainer.cfg.updates_per_iteration + 1):
        t = time.perf_counter()
        trainer.update()
        seconds += time.perf_counter() - t
        if (k * trainer.cfg.updates_per_iteration) % every == 0:
            curve.append(heldout_mse(trainer, *heldout))
    return curve, seconds / updates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--iterations", type=int, default=40, help="iterations of data (8,192 each)")
    ap.add_argument("--heldout", type=int, default=5, help="iterations of held-out data")
    ap.add_argument("--updates", type=int, default=400, help="gradient steps per fit")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    caps = torch.cpu.get_capabilities()
    print(
        f"machine: {cpu_name()}, avx512_bf16 {caps.get('avx512_bf16')}, "
        f"amx_bf16 {caps.get('amx_bf16')}, torch {torch.__version__}, {args.threads} threads"
    )
    torch.set_num_threads(args.threads)
    cfg = variant_config(CONFIG, args.iterations, args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = DistillTrainer(cfg, Path(tmp) / "run", show_progress=False,
                                 init_checkpoint=STUDENT)  # fmt: skip
        trainer.iteration = cfg.warmup_iterations  # past the BC warm-up: DAgger's mix
        obs = trainer.env.reset()
        t = time.perf_counter()
        for _ in range(args.iterations):
            obs, _ = trainer.collect(obs)
        n = trainer.data_n
        for _ in range(args.heldout):
            obs, _ = trainer.collect(obs)
        collect_s = time.perf_counter() - t
        heldout = (trainer.data_obs[n : trainer.data_n].clone(),
                   trainer.data_act[n : trainer.data_n].clone())  # fmt: skip
        trainer.data_n = trainer.data_ptr = n  # the fit sees the training part only
        print(f"data: {n} samples for the fit, {heldout[0].shape[0]} held out "
              f"({collect_s:.0f} s to collect), {len(cfg.clips)} clips")  # fmt: skip
        warm = copy.deepcopy(trainer.student.state_dict())
        torch.manual_seed(cfg.seed)
        fresh_student = build_actor(cfg.policy, trainer.env.obs_dim, trainer.env.act_dim)
        fresh_student.normalizer.load_state_dict(trainer.student.normalizer.state_dict())
        fresh = fresh_student.state_dict()
        step = cfg.updates_per_iteration  # gradient steps per update() call
        every = max(args.updates // 8 // step, 1) * step
        print(f"held-out action MSE every {every} updates (fp32 evaluation)")
        for name, state, lr in (("warm", warm, 3e-5), ("fresh", fresh, 3e-4)):
            for bf16 in (False, True):
                curve, per = fit(trainer, state, lr, bf16, args.updates, every, heldout)
                text = " ".join(f"{x:.3e}" for x in curve)
                print(f"  {name:5s} lr {lr:g} {'bf16' if bf16 else 'fp32'}: {text}  "
                      f"({1000 * per:.0f} ms/update)")  # fmt: skip


if __name__ == "__main__":
    main()
