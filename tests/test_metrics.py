"""gt_err, per-clip summaries, failures and success rate against hand-computed values."""

import pytest
import torch

from polymimic.env import metrics as M


def test_gt_err_is_mean_over_bodies_of_l2():
    sim = torch.zeros(2, 4, 3)
    ref = torch.zeros(2, 4, 3)
    ref[0, 0] = torch.tensor([3.0, 4.0, 0.0])  # 5 m
    ref[0, 1] = torch.tensor([0.0, 0.0, 1.0])  # 1 m
    ref[1] = torch.tensor([0.0, 0.1, 0.0])  # 0.1 m on every body
    assert M.gt_err(sim, ref).tolist() == pytest.approx([1.5, 0.1])
    assert M.max_body_err(sim, ref).tolist() == pytest.approx([5.0, 0.1])


def test_clip_summary_mean_and_max_with_mask():
    g = torch.tensor([[0.1, 0.2], [0.3, 0.9], [0.2, 5.0]])  # (T=3, C=2)
    valid = torch.tensor([[True, True], [True, True], [True, False]])  # clip 1 has 2 steps
    mean, mx = M.clip_summary(g, valid)
    assert mean.tolist() == pytest.approx([0.2, 0.55])
    assert mx.tolist() == pytest.approx([0.3, 0.9])
    mean, mx = M.clip_summary(g)
    assert mx.tolist() == pytest.approx([0.3, 5.0])
    with pytest.raises(ValueError):
        M.clip_summary(g, torch.zeros(3, 2, dtype=torch.bool))


def test_failures_and_success_rate():
    mx = torch.tensor([0.1, 0.5, 0.51, 2.0])
    fails = M.failures(mx)
    assert fails.tolist() == [False, False, True, True]  # 0.5 itself is not a failure
    assert M.success_rate(fails) == pytest.approx(0.5)
    assert M.success_rate(torch.zeros(3, dtype=torch.bool)) == 1.0
