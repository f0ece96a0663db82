"""Failure-weighted training starts (polymimic.env.starts) and their use in the TrackingEnv."""

import math

import pytest
import torch

from polymimic.env.starts import AdaptiveStartConfig, FailureStarts, bin_weights
from polymimic.env.tracking import TrackingEnv, TrackingEnvConfig
from polymimic.errors import UserError
from polymimic.learn.config import make_config
from polymimic.learn.train import PPOTrainer


def _sampler(durations=(1.2, 3.0), weights=(1.0, 1.0), **cfg):
    cfg = AdaptiveStartConfig(enabled=True, **cfg)
    return FailureStarts(torch.tensor(durations, dtype=torch.float64), torch.tensor(weights), cfg)


def test_bin_weights_look_ahead_within_the_clip_only():
    rate = torch.tensor([[0.0, 0.0, 1.0, 0.0], [0.0, 2.0, 9.0, 9.0]], dtype=torch.float64)
    valid = torch.tensor([[True, True, True, True], [True, True, False, False]])
    w = bin_weights(rate, valid, lookahead=0.5, lookahead_bins=2)
    # clip 0: the failing bin itself, then 0.5 and 0.25 of it one and two bins ahead
    assert w[0].tolist() == [0.25, 0.5, 1.0, 0.0]
    # clip 1 has two bins: the invalid ones' values neither count nor get weight
    assert w[1].tolist() == [1.0, 2.0, 0.0, 0.0]
    assert torch.equal(bin_weights(rate, valid, 0.5, 0), torch.where(valid, rate, 0.0))


def test_without_failures_the_draw_is_the_uniform_one():
    s = _sampler(durations=(1.2, 3.0), weights=(1.0, 3.0))
    p = s.probabilities()
    assert p.sum().item() == pytest.approx(1.0)
    # clip 0: bins of 0.5, 0.5 and the last 0.2 s, a quarter of the clip weight
    assert p[0, :3].tolist() == pytest.approx([0.25 * x / 1.2 for x in (0.5, 0.5, 0.2)])
    assert p[0, 3:].sum() == 0 and p[1].sum().item() == pytest.approx(0.75)
    s.record(torch.tensor([0, 1]), torch.tensor([0.1, 2.9]), torch.tensor([False, False]))
    assert torch.equal(s.probabilities(), p)  # visits alone change nothing


def test_starts_go_ahead_of_where_the_policy_fails():
    s = _sampler(durations=(1.2, 3.0), uniform_share=0.2, lookahead=0.8, lookahead_bins=2)
    clips = torch.tensor([1] * 10 + [0] * 10)
    times = torch.tensor([2.2] * 10 + [0.3] * 10, dtype=torch.float64)  # clip 1, bin 4
    failed = torch.tensor([True] * 5 + [False] * 15)
    for _ in range(20):
        s.record(clips, times, failed)
    p = s.probabilities()
    assert p.sum().item() == pytest.approx(1.0)
    # the failing bin and the two before it share the adaptive 0.8 as 1 : 0.8 : 0.64
    adaptive = p[1] - 0.2 * s.uniform[1]
    assert adaptive[4].item() == pytest.approx(0.8 / 2.44)
    assert adaptive[3].item() == pytest.approx(0.8 * 0.8 / 2.44)
    assert adaptive[2].item() == pytest.approx(0.8 * 0.64 / 2.44)
    assert adaptive[[0, 1, 5]].abs().max() < 1e-12
    # clip 0 never failed: it keeps its share of the uniform draw
    assert s.clip_shares()[0].item() == pytest.approx(0.2 * 0.5)
    g = torch.Generator().manual_seed(0)
    c, t = s.sample(20000, generator=g)
    in_bins = (c == 1) & (t >= 1.0) & (t < 2.5)
    assert in_bins.double().mean().item() == pytest.approx(0.8 + 0.2 * 0.5 * 1.5 / 3.0, abs=0.02)
    assert (t >= 0).all() and (t[c == 0] < 1.2).all() and (t[c == 1] < 3.0).all()


def test_counts_decay_and_start_prob_still_starts_at_zero():
    s = _sampler(memory_steps=10.0)
    s.record(torch.tensor([1]), torch.tensor([2.2]), torch.tensor([True]))
    for _ in range(10):
        s.record(torch.tensor([0]), torch.tensor([0.1]), torch.tensor([False]))
    assert s.fails.sum().item() == pytest.approx(math.exp(-1.0))
    g = torch.Generator().manual_seed(1)
    _, t = s.sample(4000, generator=g, start_prob=0.3)
    assert (t == 0).double().mean().item() == pytest.approx(0.3, abs=0.03)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert all(torch.equal(a, b) for a, b in zip(s.sample(50, g1), s.sample(50, g2), strict=True))


def test_env_uses_it_for_training_resets_only(library2):
    cfg = TrackingEnvConfig(seed=2, adaptive_starts={"enabled": True, "bin_s": 0.25})
    env = TrackingEnv(library2, 8, cfg)
    assert env.start_sampler is not None
    env.reset()
    for _ in range(3):
        env.step(torch.zeros(8, 69))
    assert env.start_sampler.visits.sum().item() == pytest.approx(
        8 * sum(math.exp(-k / 1000.0) for k in range(3))
    )
    assert TrackingEnv(library2, 4, cfg, eval_mode=True).start_sampler is None
    assert TrackingEnv(library2, 4, TrackingEnvConfig()).start_sampler is None
    # a config written before the option existed still loads, with it off
    old = TrackingEnvConfig().to_dict()
    old.pop("adaptive_starts")
    assert TrackingEnvConfig.from_dict(old).adaptive_starts.enabled is False
    with pytest.raises(UserError, match="bin_s"):
        TrackingEnvConfig(adaptive_starts={"bin_s": 0})


def test_a_training_run_logs_the_start_shift_and_resumes_its_counts(tmp_path):
    run = tmp_path / "run"
    on = ["env.adaptive_starts.enabled=true", "eval_every=1000", "save_every=1"]
    cfg = make_config("tiny", ["max_iterations=2", *on], clips=("walk",))
    first = PPOTrainer(cfg, run, show_progress=False)
    first.train()
    header = (run / "metrics.csv").read_text().splitlines()[0].split(",")
    assert "starts_shift" in header
    saved = first.env.start_sampler.state_dict()
    assert saved["visits"].sum() > 0
    again = PPOTrainer(None, run, resume=True, show_progress=False, overrides=["max_iterations=2"])
    assert torch.equal(again.env.start_sampler.visits, saved["visits"])
    assert torch.equal(again.env.start_sampler.fails, saved["fails"])
