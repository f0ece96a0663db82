"""Run by torchrun in tests/test_distributed.py: train a tiny expert, dump this rank's weights."""

import sys
from pathlib import Path

import torch

from polymimic.learn import distributed
from polymimic.learn.config import make_config
from polymimic.learn.train import PPOTrainer

out = Path(sys.argv[1])
trainer = PPOTrainer(make_config("tiny", clips=("walk",)), out / "run", show_progress=False)
before = {k: v.clone() for k, v in trainer.actor.state_dict().items()}
summary = trainer.train()
rank = distributed.rank()
state = {f"actor.{k}": v for k, v in trainer.actor.state_dict().items()}
state.update({f"critic.{k}": v for k, v in trainer.critic.state_dict().items()})
state["changed"] = torch.tensor(
    any(not torch.equal(before[k], v) for k, v in trainer.actor.state_dict().items())
)
state["world_size"] = torch.tensor(distributed.world_size())
state["samples"] = torch.tensor(summary["samples"])
torch.save(state, out / f"rank{rank}.pt")
distributed.shutdown()
