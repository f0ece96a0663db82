"""gt_err and the max body error against hand-computed values."""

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
