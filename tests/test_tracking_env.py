"""The batched TrackingEnv: RSI, spawn offsets, termination, truncation, modes, bad inputs."""

import json
import math

import numpy as np
import pytest
import torch

from polymimic import humanoid
from polymimic.env.check import demo_clip, run_check
from polymimic.env.tracking import TrackingEnv, TrackingEnvConfig
from polymimic.errors import UserError
from polymimic.motion.library import MotionLibrary

TOL = 2e-4  # m: float32 plus lerped body positions between frames vs FK of the lerped qpos


@pytest.fixture(scope="module")
def clip():
    return demo_clip()


def test_shapes_layout_and_info(library):
    env = TrackingEnv(library, 4, TrackingEnvConfig(num_future=2))
    obs = env.reset()
    assert obs.shape == (4, 1224) == (4, env.obs_dim)
    assert env.act_dim == 69
    json.dumps(env.obs_layout)
    json.dumps(env.sim_info)
    assert env.sim_info["control_dt"] == pytest.approx(1 / 30)
    obs, r, term, trunc, info = env.step(torch.zeros(4, 69))
    assert obs.shape == (4, 1224) and obs.dtype == torch.float32
    assert r.shape == term.shape == trunc.shape == (4,)
    assert term.dtype == trunc.dtype == torch.bool
    assert set(info["reward_terms"]) == {"gp", "gr", "rh", "jv", "jav", "energy", "total"}
    for key in ("gt_err", "max_body_err", "diverged", "final_obs", "clip_ids", "times"):
        assert key in info
    assert env.config.num_future == 2 and TrackingEnv(library, 1, {"num_future": 0}).obs_dim == 358
    cfg = TrackingEnvConfig(action_mode="residual", sim={"substeps": 8, "timestep": 1 / 240})
    assert cfg.sim.control_dt == pytest.approx(1 / 30)
    assert TrackingEnvConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_gt_err_is_zero_after_rsi_and_invariant_to_spawn_shifts(library):
    """RSI from the reference, simulator FK recomputed: gt_err ~ 0 wherever the envs spawn."""
    n = 16
    base = TrackingEnv(library, n, TrackingEnvConfig(seed=3))
    base.reset()
    gt0 = base.gt_err()  # runs a MuJoCo forward pass of the freshly set states first
    assert gt0.abs().max() < TOL
    shifts = (
        dict(spawn_spacing=4.0),
        dict(spawn_jitter=25.0),
        dict(spawn_spacing=3.0, spawn_jitter=2.0),
    )
    for extra in shifts:
        env = TrackingEnv(library, n, TrackingEnvConfig(seed=3, **extra))
        env.reset()
        assert torch.equal(env.clip_ids, base.clip_ids) and torch.equal(env.times, base.times)
        root_shift = env.sim.qpos[:, :2] - base.sim.qpos[:, :2]
        assert root_shift.abs().max() > 1.0  # the characters really moved
        torch.testing.assert_close(root_shift.float(), env.spawn_offset[:, :2], atol=1e-5,
                                   rtol=0)  # fmt: skip
        gt = env.gt_err()
        assert gt.abs().max() < TOL
        torch.testing.assert_close(gt, gt0, atol=2e-5, rtol=0)
        # and the whole observation does not see the shift either
        torch.testing.assert_close(env.obs, base.obs, atol=1e-4, rtol=1e-4)


def test_reference_drive_tracks_perfectly_and_truncates_at_clip_end(library):
    cfg = TrackingEnvConfig(drive="reference", start_prob=1.0, spawn_spacing=2.0)
    env = TrackingEnv(library, 3, cfg)
    env.reset()
    steps = round(library.durations[0].item() * 30)
    for k in range(1, steps + 1):
        obs, r, term, trunc, info = env.step(torch.zeros(3, 69))
        assert info["gt_err"].max() < TOL
        assert not term.any()
        assert trunc.all() == (k == steps), k
        torch.testing.assert_close(r, torch.full((3,), 1.2), atol=1e-3, rtol=0)
    assert torch.all(env.times == 0) and torch.all(env.episode_step == 0)  # auto-reset


def test_early_termination_only_after_grace(library):
    env = TrackingEnv(library, 32, TrackingEnvConfig(seed=1))
    env.reset()
    gen = torch.Generator().manual_seed(0)
    terminated_any = False
    for _ in range(30):
        a = torch.rand(32, 69, generator=gen) * 2 - 1
        _, _, term, trunc, info = env.step(a)
        failed = term & ~info["diverged"]
        assert torch.all(info["episode_step"][failed] > 5)
        assert torch.all(info["max_body_err"][failed] > 0.25)
        terminated_any |= bool(failed.any())
        assert torch.all(env.episode_step[term | trunc] == 0)  # auto-reset
    assert terminated_any  # random targets lose track quickly


def test_final_obs_and_reset_rows(library):
    env = TrackingEnv(library, 8, TrackingEnvConfig(seed=2))
    env.reset()
    for _ in range(40):
        a = torch.rand(8, 69) * 2 - 1
        obs, _, term, trunc, info = env.step(a)
        done = term | trunc
        if done.any() and not done.all():
            break
    assert done.any()
    torch.testing.assert_close(obs[~done], info["final_obs"][~done])
    assert not torch.allclose(obs[done], info["final_obs"][done])


def test_eval_mode(library2):
    # reference + U(+-1 rad) targets: far off the clip, inside what the physics holds stably
    cfg = TrackingEnvConfig(action_mode="residual", residual_scale=1.0)
    env = TrackingEnv(library2, 3, cfg, eval_mode=True)
    env.reset()
    assert env.clip_ids.tolist() == [0, 1, 0] and torch.all(env.times == 0)
    short = round(library2.durations[1].item() * 30)
    gen = torch.Generator().manual_seed(0)
    for _ in range(short):
        a = torch.rand(3, 69, generator=gen) * 2 - 1  # would terminate in training
        _, _, term, trunc, info = env.step(a)
        assert not (term & ~info["diverged"]).any()
    assert trunc.tolist() == [False, True, False]
    assert env.clip_ids.tolist() == [0, 1, 0] and env.times[1] == 0
    with pytest.raises(UserError):
        TrackingEnv(library2, 2, eval_mode=True, eval_clip_ids=[0, 2])


def test_action_modes(library):
    env = TrackingEnv(library, 2, TrackingEnvConfig(action_mode="absolute"))
    env.reset()
    a = torch.zeros(2, 69)
    a[0, 0], a[1, 0] = 0.5, 3.0  # the second is clamped to 1
    env.step(a)
    assert env.sim.ctrl[0, 0].item() == pytest.approx(math.pi / 2, rel=1e-6)
    assert env.sim.ctrl[1, 0].item() == pytest.approx(math.pi, rel=1e-6)

    cfg = TrackingEnvConfig(action_mode="residual", residual_scale=0.25, start_prob=1.0)
    env = TrackingEnv(library, 2, cfg)
    env.reset()
    nxt = library.state(env.clip_ids, env.times + env.dt).dof_pos
    a = torch.zeros(2, 69)
    a[:, 3] = -1.0
    env.step(a)
    expected = nxt.double().clone()
    expected[:, 3] -= 0.25
    torch.testing.assert_close(env.sim.ctrl, expected, atol=1e-5, rtol=0)


def test_divergence_in_one_env_does_not_take_down_the_batch(library):
    env = TrackingEnv(library, 4, TrackingEnvConfig(seed=0))
    env.reset()
    env.sim.qvel[1, 20] = float("nan")
    obs, r, term, trunc, info = env.step(torch.zeros(4, 69))
    assert info["diverged"].tolist() == [False, True, False, False]
    assert term[1] and info["divergence_count"] == 1 == env.sim.divergence_count
    assert torch.isfinite(obs).all() and torch.isfinite(r).all()
    assert torch.isfinite(info["final_obs"]).all()
    assert env.episode_step[1] == 0  # reset to a fresh reference state
    obs, r, *_ = env.step(torch.zeros(4, 69))
    assert torch.isfinite(obs).all() and env.sim.divergence_count == 1


def test_random_actions_never_produce_nan(library):
    """1k steps of uniform random actions (the 10k x 256 soak is in benchmarks/)."""
    n = 32
    env = TrackingEnv(library, n, TrackingEnvConfig(seed=5))
    env.reset()
    gen = torch.Generator().manual_seed(5)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the checks below are tiny; 2 threads stall on a busy machine
    try:
        for _ in range(1000):
            obs, r, term, trunc, info = env.step(torch.rand(n, 69, generator=gen) * 2 - 1)
            assert torch.isfinite(obs).all() and torch.isfinite(r).all()
            assert torch.isfinite(info["final_obs"]).all()
    finally:
        torch.set_num_threads(threads)


def test_seeded_resets_are_reproducible(library):
    a = TrackingEnv(library, 6, TrackingEnvConfig(seed=11)).reset()
    b = TrackingEnv(library, 6, TrackingEnvConfig(seed=11)).reset()
    torch.testing.assert_close(a, b)
    other = TrackingEnv(library, 6, TrackingEnvConfig(seed=12)).reset()
    assert not torch.allclose(a, other)  # the seed is used: other RSI draws


def test_rsi_start_share(library):
    env = TrackingEnv(library, 2000, TrackingEnvConfig(start_prob=0.2), sim=_FakeSim(2000))
    env.reset()
    share = (env.times == 0).double().mean().item()
    assert 0.15 < share < 0.25


class _FakeSim:
    """Enough of the backend protocol for reset-only tests (no physics)."""

    def __init__(self, n):
        self.num_envs, self.control_dt, self.divergence_count = n, 1 / 30, 0
        nb = humanoid.NUM_BODIES
        self.body_pos = torch.zeros(n, nb, 3)

    def set_state(self, ids, qpos, qvel, forward=True):
        pass

    def info(self):
        return {}


def test_bad_inputs(library):
    env = TrackingEnv(library, 2)
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(3, 69))
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(2, 68))
    bad = torch.zeros(2, 69)
    bad[1, 5] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)
    with pytest.raises(ValueError, match="floating"):
        env.step(torch.zeros(2, 69, dtype=torch.long))
    for n in (0, -3, 1.5):
        with pytest.raises(UserError):
            TrackingEnv(library, n)
    for bad_cfg in (dict(action_mode="torque"), dict(num_future=-1), dict(drive="ghost"),
                    dict(start_prob=1.5), dict(termination_threshold=0.0)):  # fmt: skip
        with pytest.raises(UserError):
            TrackingEnvConfig(**bad_cfg)
    with pytest.raises(UserError):
        TrackingEnvConfig.from_dict({"no_such_field": 1})
    with pytest.raises(UserError):
        MotionLibrary.from_names(["no_such_clip_anywhere"])
    with pytest.raises(UserError):
        run_check(clip="no_such_clip_anywhere")
    with pytest.raises(UserError):
        run_check(clip=library, agent="zero")  # not a clip name, path or Clip


def test_run_check(clip):
    ref = run_check(clip, agent="reference")
    assert ref["gt_err_max"] < TOL and ref["ended"] == "clip end at step 60"
    assert ref["reward_terms_mean"]["gp"] == pytest.approx(1.0, abs=1e-3)
    assert "gt_err" in ref["text"] and "clip end" in ref["text"]
    zero = run_check(clip, agent="zero", seed=1)
    assert set(zero["reward_terms_mean"]) >= {"gp", "gr", "rh", "jv", "jav", "energy"}
    rnd = run_check(clip, agent="random", seed=1)
    assert rnd["ended"].startswith("terminated by tracking error at step")
    assert rnd["steps"] > 5  # never inside the grace period
    with pytest.raises(UserError):
        run_check(clip, agent="monkey")


def test_spawn_offset_is_applied_in_one_place(library):
    """Changing only the offsets moves the simulated bodies by exactly the offset."""
    env = TrackingEnv(library, 2, TrackingEnvConfig(spawn_spacing=5.0))
    env.reset()
    env.sync_kinematics()
    ref = library.state(env.clip_ids, env.times)
    delta = env.sim.body_pos - ref.body_pos
    np.testing.assert_allclose(
        delta.numpy(), env.spawn_offset[:, None].expand_as(delta).numpy(), atol=TOL
    )
