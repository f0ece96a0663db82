"""The evaluation steps only what still scores: envs grouped by their step counts, same results."""

import dataclasses
import itertools

import numpy as np
import pytest
import torch

from polymimic.dataset import SHIPPED_EXPERTS
from polymimic.env.factory import make_env, make_library
from polymimic.eval.core import PerturbedEvalConfig, TrialPlan, length_groups, run_plan
from polymimic.policy.loader import load_policy
from polymimic.sim.cpu import CpuSim

EXPERT = SHIPPED_EXPERTS / "skip_to_stand.pt"


def _cost(steps, groups, overhead):
    return sum(max(steps[i] for i in g) * (len(g) + overhead) for g in groups)


def test_length_groups_are_the_cheapest_runs_of_sorted_counts():
    steps = torch.tensor([40, 10, 40, 10, 40])
    assert [g.tolist() for g in length_groups(steps, overhead=0)] == [[1, 3], [0, 2, 4]]
    # a second group's fixed cost (10 x its 10 steps) outweighs the 2 x 30 env-steps it saves
    assert [g.tolist() for g in length_groups(steps, overhead=10)] == [[0, 1, 2, 3, 4]]
    rng = np.random.default_rng(0)
    for _ in range(200):  # against every cut of the sorted counts
        s = rng.integers(1, 6, rng.integers(1, 7))
        overhead = float(rng.choice([0, 1, 3, 8]))
        order = sorted(range(len(s)), key=lambda i: (s[i], i))
        best = min(
            _cost(s, [order[a:b] for a, b in itertools.pairwise([0, *cut, len(s)])], overhead)
            for k in range(len(s))
            for cut in itertools.combinations(range(1, len(s)), k)
        )
        groups = length_groups(torch.as_tensor(s), overhead)
        assert sorted(i for g in groups for i in g.tolist()) == list(range(len(s)))
        assert _cost(s, [g.tolist() for g in groups], overhead) == pytest.approx(best)


@pytest.fixture
def counted(monkeypatch):
    """The env-steps the cpu simulator runs: [total], reset by the test."""
    total = [0]
    step = CpuSim.step

    def counting(self, pd_targets):
        total[0] += self.num_envs
        return step(self, pd_targets)

    monkeypatch.setattr(CpuSim, "step", counting)
    return total


def _equal(a, b) -> bool:
    fields = ("clip_ids", "steps", "gt_err", "gt_err_max", "first_failure_s")
    return all(
        torch.equal(getattr(a, f).nan_to_num(-1), getattr(b, f).nan_to_num(-1)) for f in fields
    )


def test_a_short_and_a_long_clip_step_only_their_own_lengths(counted):
    policy = load_policy(EXPERT)
    env_cfg = policy.env_config()
    library = make_library(env_cfg, ["skip_to_stand", "walk"])

    def build(ids):
        return make_env(env_cfg, library, len(ids), eval_mode=True, eval_clip_ids=ids)

    def run(plan, grouped):
        counted[0] = 0
        trials = run_plan(policy.actor, build, plan, grouped, overhead=0)
        return trials, counted[0]

    # one short and one long clip (cropped to keep the test fast)
    short, long = 8, 40
    nominal = TrialPlan(torch.tensor([0, 1]), torch.zeros(2, dtype=torch.long),
                        torch.tensor([short, long]))  # fmt: skip
    grouped, stepped = run(nominal, True)
    batch, batch_stepped = run(nominal, False)
    assert batch_stepped == 2 * long and stepped == short + long
    assert _equal(grouped, batch)  # bitwise: the actor sees one batch of both envs
    # alone (a batch of one) the actor's float32 rounding differs: over 40 steps the figures
    # agree to 5e-9, over whole clips the difference grows (the walk expert: 0.0542 alone,
    # 0.0528 in a batch); so grouping keeps the one batch for the actor
    for i in range(2):
        one = TrialPlan(
            nominal.clip_ids[i : i + 1], nominal.start_steps[:1], nominal.steps[i : i + 1]
        )
        alone, _ = run(one, False)
        assert float(alone.gt_err[0]) == pytest.approx(float(batch.gt_err[i]), abs=1e-6)

    # perturbed trials (random starts, perturbations) split across groups: the same numbers
    plan = TrialPlan.perturbed(library.durations, env_cfg.sim.control_dt,
                               PerturbedEvalConfig(trials=3))  # fmt: skip
    plan = dataclasses.replace(plan, steps=torch.tensor([6, 30, 12, 6, 30, 12]))
    grouped, stepped = run(plan, True)
    batch, batch_stepped = run(plan, False)
    assert stepped == 2 * (6 + 12 + 30) < batch_stepped == 6 * 30
    assert _equal(grouped, batch) and (grouped.gt_err > 0).all()
