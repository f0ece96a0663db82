"""The Gymnasium interfaces: one env (gymnasium's env checker passes) and the batched VectorEnv."""

import importlib
import sys

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium", reason="pip install polymimic[gym]")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402

from polymimic.env.gym_env import TrackingGymEnv, TrackingVectorEnv  # noqa: E402
from polymimic.env.tracking import TrackingEnv, TrackingEnvConfig  # noqa: E402
from polymimic.errors import UserError  # noqa: E402

OBS_DIM_1 = 358 + 433  # one future frame


def test_reset_step_api(library):
    env = TrackingGymEnv(library, TrackingEnvConfig(num_future=1))
    obs, info = env.reset(seed=3)
    assert isinstance(obs, np.ndarray) and obs.dtype == np.float32 and obs.shape == (OBS_DIM_1,)
    assert isinstance(env.observation_space, gym.spaces.Box)
    assert env.observation_space.shape == obs.shape and env.observation_space.contains(obs)
    assert env.action_space.shape == (69,) and env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1.0) and np.all(env.action_space.high == 1.0)
    assert info == {"clip_id": 0, "time": env.env.times[0].item()}
    np.testing.assert_array_equal(env.reset(seed=3)[0], obs)  # the seed fixes the RSI draw
    assert not np.array_equal(env.reset(seed=4)[0], obs)  # and is not ignored
    obs, reward, terminated, truncated, info = env.step(np.zeros(69, dtype=np.float32))
    assert obs.shape == (OBS_DIM_1,) and obs.dtype == np.float32 and isinstance(reward, float)
    assert isinstance(terminated, bool) and isinstance(truncated, bool)
    assert set(info) == {"reward_terms", "gt_err", "max_body_err", "diverged", "clip_id", "time"}
    assert isinstance(info["gt_err"], float) and isinstance(info["diverged"], bool)
    assert info["reward_terms"]["total"] == pytest.approx(reward)


def test_episode_end_returns_the_terminal_observation_and_needs_reset(library):
    env = TrackingGymEnv(library)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(200):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 69))
        if term or trunc:
            break
    assert term  # random actions make it fall
    assert np.all(np.isfinite(obs))
    # the batched env has already started a new episode; the wrapper returned the old one's end
    assert env.env.episode_step[0] == 0
    assert not np.allclose(obs, env.env.obs[0].numpy())
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(69))
    env.reset()
    env.step(np.zeros(69))


@pytest.mark.filterwarnings("ignore:.*Box observation space")
def test_gymnasium_env_checker_passes(library):
    env = TrackingGymEnv(library)
    assert isinstance(env, gym.Env)
    check_env(env, skip_render_check=True)


def test_missing_gymnasium_is_a_user_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # makes `import gymnasium` fail
    monkeypatch.delitem(sys.modules, "polymimic.env.gym_env")
    with pytest.raises(UserError, match=r"pip install polymimic\[gym\]") as e:
        importlib.import_module("polymimic.env.gym_env")
    assert "\n" not in str(e.value)


def test_vector_env_spaces_shapes_and_dtypes(library2):
    n = 3
    env = TrackingVectorEnv(TrackingEnv(library2, n, TrackingEnvConfig(num_future=1)))
    assert isinstance(env, gym.vector.VectorEnv) and env.num_envs == n
    assert env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert env.single_observation_space.shape == (OBS_DIM_1,)
    assert env.observation_space.shape == (n, OBS_DIM_1)
    assert env.single_action_space.shape == (69,) and env.action_space.shape == (n, 69)
    assert env.action_space.dtype == env.observation_space.dtype == np.float32
    obs, info = env.reset(seed=1)
    assert obs.shape == (n, OBS_DIM_1) and obs.dtype == np.float32
    assert env.observation_space.contains(obs)
    assert info["clip_id"].shape == info["time"].shape == (n,)
    start = info["time"]
    env.action_space.seed(0)
    out = env.step(env.action_space.sample())
    obs, reward, terminated, truncated, info = out
    assert obs.shape == (n, OBS_DIM_1) and obs.dtype == np.float32
    assert reward.shape == terminated.shape == truncated.shape == (n,)
    assert reward.dtype == np.float32
    assert terminated.dtype == truncated.dtype == np.bool_
    for key in ("gt_err", "max_body_err", "diverged", "clip_id", "time"):
        assert isinstance(info[key], np.ndarray) and info[key].shape == (n,), key
    assert info["reward_terms"]["total"] == pytest.approx(float(reward.mean()), abs=1e-6)
    np.testing.assert_allclose(info["time"], start + 1 / 30)  # the step taken, one dt on
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((n - 1, 69), dtype=np.float32))


def test_vector_env_seeding_is_deterministic(library2):
    def rollout(seed, steps=5):
        env = TrackingVectorEnv(TrackingEnv(library2, 4))
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(7)
        out = [obs]
        for _ in range(steps):
            out.append(env.step(rng.uniform(-0.3, 0.3, (4, 69)))[0])
        return np.stack(out)

    a = rollout(5)
    np.testing.assert_array_equal(a, rollout(5))
    assert not np.allclose(a[0], rollout(6)[0])  # another seed, other RSI draws


def test_vector_env_reports_episode_ends_and_returns_the_reset_observation(library2):
    # eval mode: env 0 plays the 2 s clip, env 1 the 1 s one; each starts at t = 0
    cfg = TrackingEnvConfig(action_mode="residual")
    env = TrackingVectorEnv(TrackingEnv(library2, 2, cfg, eval_mode=True))
    first, _ = env.reset()
    zeros = np.zeros((2, 69), dtype=np.float32)
    short = round(library2.durations[1].item() * 30)  # 30 steps to the end of the short clip
    for _ in range(short - 1):
        _, _, term, trunc, info = env.step(zeros)
        assert not (term.any() or trunc.any()) and "final_obs" not in info
    obs, _, term, trunc, info = env.step(zeros)
    np.testing.assert_array_equal(trunc, [False, True])
    assert not term.any()
    np.testing.assert_array_equal(info["_final_obs"], [False, True])
    assert info["final_obs"].dtype == object and info["final_obs"][0] is None
    final = info["final_obs"][1]
    assert final.shape == env.single_observation_space.shape and final.dtype == np.float32
    # the returned observation of the ended env is the new episode's first (clip start again)
    np.testing.assert_allclose(obs[1], first[1], atol=1e-6)
    assert not np.allclose(final, first[1], atol=1e-3)
    assert info["clip_id"][1] == 1 and info["time"][1] == pytest.approx(1.0)  # the step taken
    assert env.env.times[1].item() == 0.0
