"""Run by torchrun in tests/test_distributed.py: distil tiny experts, dump this rank's student."""

import sys
from pathlib import Path

import torch

from polymimic.learn import distributed
from polymimic.learn.config import make_distill_config
from polymimic.learn.distill import DistillTrainer

out = Path(sys.argv[1])
clips = ("walk", "swing")
experts = {c: str(out / "experts" / f"{c}.pt") for c in clips}
cfg = make_distill_config("smoke", clips=clips, experts=experts, dagger_ratio=0.5)
trainer = DistillTrainer(cfg, out / "run", show_progress=False)
before = {k: v.clone() for k, v in trainer.student.state_dict().items()}
summary = trainer.train()
state = {k: v for k, v in trainer.student.state_dict().items()}
state["changed"] = torch.tensor(any(not torch.equal(before[k], v) for k, v in state.items()))
state["world_size"] = torch.tensor(distributed.world_size())
state["samples"] = torch.tensor(summary["samples"])
state["data_n"] = torch.tensor(trainer.data_n)
torch.save(state, out / f"rank{distributed.rank()}.pt")
distributed.shutdown()
