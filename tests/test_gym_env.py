"""The Gymnasium-style single-env wrapper (works with or without gymnasium installed)."""

import numpy as np
import pytest

from polymimic.env import gym_env
from polymimic.env.check import demo_clip
from polymimic.env.gym_env import TrackingGymEnv, _Box
from polymimic.env.tracking import TrackingEnvConfig
from polymimic.motion.library import MotionLibrary


@pytest.fixture(scope="module")
def library():
    return MotionLibrary([demo_clip()])


def test_reset_step_api(library):
    env = TrackingGymEnv(library, TrackingEnvConfig(num_future=1))
    obs, info = env.reset(seed=3)
    assert isinstance(obs, np.ndarray) and obs.dtype == np.float32 and obs.shape == (358 + 433,)
    assert env.observation_space.shape == obs.shape
    assert env.action_space.shape == (69,)
    assert np.all(env.action_space.low == -1.0) and np.all(env.action_space.high == 1.0)
    assert "clip_id" in info
    obs2, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, obs2)  # seeded
    out = env.step(np.zeros(69, dtype=np.float32))
    assert len(out) == 5
    obs, reward, terminated, truncated, info = out
    assert obs.shape == (791,) and isinstance(reward, float)
    assert isinstance(terminated, bool) and isinstance(truncated, bool)
    assert {"reward_terms", "gt_err", "max_body_err", "diverged"} <= set(info)


def test_episode_end_needs_reset(library):
    env = TrackingGymEnv(library)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(200):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 69))
        if term or trunc:
            break
    assert term or trunc
    assert np.all(np.isfinite(obs))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(69))
    env.reset()
    env.step(np.zeros(69))


@pytest.mark.filterwarnings("ignore:.*Box observation space")
def test_gymnasium_compatibility(library):
    gym = pytest.importorskip("gymnasium")
    env = TrackingGymEnv(library)
    assert isinstance(env, gym.Env)
    from gymnasium.utils.env_checker import check_env

    check_env(env, skip_render_check=True)


def test_fallback_box():
    box = _Box(-1.0, 1.0, (3,))
    box.seed(0)
    x = box.sample()
    assert x.shape == (3,) and box.contains(x) and not box.contains(np.full(3, 2.0))
    assert gym_env._box(-1.0, 1.0, (2,)).shape == (2,)
