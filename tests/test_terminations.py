"""Early termination and clip-end truncation."""

import torch

from polymimic.env import terminations as T


def test_body_errors_and_threshold_is_strict():
    sim = torch.zeros(3, 24, 3)
    ref = torch.zeros(3, 24, 3)
    ref[0, 4] = torch.tensor([0.3, 0.4, 0.0])  # 0.5 m on one body
    ref[1, 2] = torch.tensor([0.0, 0.0, 0.25])  # exactly at the threshold: not a failure
    errs = T.body_pos_errors(sim, ref)
    assert errs.shape == (3, 24)
    max_err = errs.amax(-1)
    assert max_err.tolist() == [0.5, 0.25, 0.0]
    steps = torch.tensor([10, 10, 10])
    assert T.tracking_failed(max_err, steps, 0.25, 5).tolist() == [True, False, False]


def test_grace_period():
    max_err = torch.full((7,), 1.0)
    steps = torch.arange(7)  # 0..6 steps since reset
    failed = T.tracking_failed(max_err, steps, 0.25, grace_steps=5)
    assert failed.tolist() == [False] * 6 + [True]


def test_clip_end_gives_floor_duration_over_dt_steps():
    dt = 1 / 30
    for duration, expected in ((2.0, 60), (2.01, 60), (1 / 30, 1), (0.02, 0)):
        t = torch.zeros(1, dtype=torch.float64)
        steps = 0
        while not T.clip_ended(t, torch.tensor([duration], dtype=torch.float64), dt)[0]:
            t += dt
            steps += 1
        assert steps == expected, duration
