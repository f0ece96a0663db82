"""Reward kernels against hand-computed values (PM2 global_tracking weights and conventions)."""

import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from polymimic.env import rewards as R
from polymimic.rotations import quat_normalize

NB = 24


def state(n=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(n, NB, 3, generator=g),
        quat_normalize(torch.randn(n, NB, 4, generator=g)),
        torch.randn(n, NB, 3, generator=g),
        torch.randn(n, NB, 3, generator=g),
    )


def terms_of(sim, ref, power=None, grace=None):
    n = sim[0].shape[0]
    power = torch.zeros(n) if power is None else power
    grace = torch.zeros(n, dtype=torch.bool) if grace is None else grace
    return R.reward_terms(*sim, *ref, power, grace)


def test_perfect_tracking_gives_the_sum_of_weights():
    ref = state()
    t = terms_of(ref, ref)
    for k in ("gp", "gr", "rh", "jv", "jav"):
        torch.testing.assert_close(t[k], torch.ones(2))
    assert R.total_reward(t).tolist() == pytest.approx([1.2, 1.2])


def test_position_term_averages_over_xyz():
    ref = state()
    sim = (ref[0] + torch.tensor([0.1, 0.0, 0.0]), *ref[1:])
    gp = terms_of(sim, ref)["gp"]
    # mean over bodies of mean over xyz of squared error = 0.01 / 3
    assert gp.tolist() == pytest.approx([math.exp(-100 * 0.01 / 3)] * 2, rel=1e-5)
    assert gp[0].item() == pytest.approx(0.71653, abs=1e-4)


def test_root_height_term():
    ref = state()
    pos = ref[0].clone()
    pos[:, 0, 2] += 0.05
    pos[:, 5, 2] += 1.0  # other bodies do not enter rh
    rh = terms_of((pos, *ref[1:]), ref)["rh"]
    assert rh.tolist() == pytest.approx([math.exp(-100 * 0.05**2)] * 2, rel=1e-5)


def test_rotation_term_uses_angle_squared_mean_over_bodies():
    ref = state()
    quat = ref[1].clone()
    turned = Rotation.from_rotvec([0.0, 0.0, 0.3]) * Rotation.from_quat(
        quat[:, 7], scalar_first=True
    )
    quat[:, 7] = torch.tensor(turned.as_quat(scalar_first=True))  # one body off by 0.3 rad
    gr = terms_of((ref[0], quat, *ref[2:]), ref)["gr"]
    assert gr.tolist() == pytest.approx([math.exp(-10 * 0.09 / NB)] * 2, rel=1e-4)
    # q and -q are the same rotation
    flipped = (ref[0], -ref[1], *ref[2:])
    torch.testing.assert_close(terms_of(flipped, ref)["gr"], torch.ones(2))


def test_velocity_terms_average_over_xyz():
    ref = state()
    sim = (ref[0], ref[1], ref[2] + torch.tensor([1.0, 0, 0]), ref[3] + torch.tensor([0, 2.0, 0]))
    t = terms_of(sim, ref)
    assert t["jv"].tolist() == pytest.approx([math.exp(-0.5 * 1 / 3)] * 2, rel=1e-5)
    assert t["jav"].tolist() == pytest.approx([math.exp(-0.1 * 4 / 3)] * 2, rel=1e-5)


def test_energy_is_minus_power_and_zero_in_grace():
    tau = torch.tensor([[10.0, -20.0] + [0.0] * 67, [1.0] * 69])
    qdot = torch.tensor([[2.0, 3.0] + [5.0] * 67, [-1.0] * 69])
    power = R.actuator_power(tau, qdot)
    assert power.tolist() == pytest.approx([80.0, 69.0])
    ref = state()
    t = terms_of(ref, ref, power, torch.tensor([False, True]))
    assert t["energy"].tolist() == pytest.approx([-80.0, 0.0])
    assert R.total_reward(t).tolist() == pytest.approx([1.2 - 80e-5, 1.2])


def test_weights_are_configurable():
    cfg = R.RewardConfig(w_gp=1.0, w_gr=0.0, w_rh=0.0, w_jv=0.0, w_jav=0.0, w_energy=0.0)
    ref = state()
    assert R.total_reward(terms_of(ref, ref), cfg).tolist() == pytest.approx([1.0, 1.0])
    assert R.RewardConfig().weights() == {
        "gp": 0.5, "gr": 0.3, "rh": 0.2, "jv": 0.1, "jav": 0.1, "energy": 1e-5,
    }  # fmt: skip
