"""Gymnasium interfaces over :class:`TrackingEnv`, numpy in and numpy out (``pip install
polymimic[gym]``).

- :class:`TrackingVectorEnv`: the whole batch as a ``gymnasium.vector.VectorEnv``, for RL
  libraries that step many envs at once. It autoresets in the same step
  (``metadata["autoreset_mode"] == AutoresetMode.SAME_STEP``), as TrackingEnv does: for an env
  whose episode ended, ``step`` returns the new episode's first observation, and the observation
  the episode ended on is in ``info["final_obs"][i]`` (marked by ``info["_final_obs"][i]``).
- :class:`TrackingGymEnv`: one humanoid as a ``gymnasium.Env``. The step that ends an episode
  returns the observation it ended on; the next ``reset()`` starts a new episode (a new RSI
  draw), and stepping before it is refused.

Seeding: ``reset(seed=s)`` reseeds the TrackingEnv's generator (RSI draws, spawn jitter), so
the same seed and actions give the same observations.
"""

from __future__ import annotations

import numpy as np
import torch

from polymimic.env.tracking import TrackingEnv, TrackingEnvConfig
from polymimic.errors import UserError

try:  # 1.1 brought AutoresetMode, which declares the same-step autoreset
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode, VectorEnv
    from gymnasium.vector.utils import batch_space
except ImportError:
    raise UserError(
        "the Gymnasium interface needs gymnasium>=1.1: pip install polymimic[gym]"
    ) from None


def _single_spaces(env: TrackingEnv) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """(observation, action) spaces of one env of ``env``: float32 observations of any value,
    actions within the env's ``action_clip`` (larger ones are clipped by the env)."""
    observation = gym.spaces.Box(-np.inf, np.inf, (env.obs_dim,), np.float32)
    clip = env.config.action_clip
    action = gym.spaces.Box(-clip, clip, (env.act_dim,), np.float32)
    return observation, action


def _numpy(t: torch.Tensor) -> np.ndarray:
    """A numpy copy (on any device): returned arrays never alias the env's tensors."""
    return t.detach().cpu().numpy().copy()


class TrackingVectorEnv(VectorEnv):
    """The N humanoids of ``env`` (a TrackingEnv, any backend or device), batched:
    ``TrackingVectorEnv(TrackingEnv(library, 64, config))``.

    ``reset(seed) -> (obs, info)``; ``step(actions) -> (obs, reward, terminated, truncated,
    info)`` with obs (N, obs_dim) float32, reward (N,) float32, terminated/truncated (N,) bool.
    Step info (numpy, of the step just taken, before any reset): ``gt_err``, ``max_body_err``
    (N,) m, ``diverged`` (N,) bool, ``clip_id`` (N,) int, ``time`` (N,) s, ``reward_terms``
    (batch means); when an episode ended, ``final_obs`` and ``_final_obs`` (see the module).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, env: TrackingEnv):
        self.env = env
        self.num_envs = env.num_envs
        self.single_observation_space, self.single_action_space = _single_spaces(self.env)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs = self.env.reset(seed=seed)
        return _numpy(obs), self._episode_info()

    def step(self, actions):
        a = torch.as_tensor(np.asarray(actions, dtype=np.float32))
        obs, reward, terminated, truncated, info = self.env.step(a)
        out = {
            "reward_terms": info["reward_terms"],
            "gt_err": _numpy(info["gt_err"]),
            "max_body_err": _numpy(info["max_body_err"]),
            "diverged": _numpy(info["diverged"]),
            "clip_id": _numpy(info["clip_ids"]),
            "time": _numpy(info["times"]),
        }
        ended = _numpy(terminated | truncated)
        if ended.any():
            # Gymnasium's same-step convention: an object array, one observation per ended env
            final_obs = np.full(self.num_envs, None, dtype=object)
            final = _numpy(info["final_obs"])
            for i in np.flatnonzero(ended):
                final_obs[i] = final[i]
            out["final_obs"], out["_final_obs"] = final_obs, ended
        return _numpy(obs), _numpy(reward), _numpy(terminated), _numpy(truncated), out

    def _episode_info(self) -> dict:
        """Clip and time of each env's current episode."""
        return {"clip_id": _numpy(self.env.clip_ids), "time": _numpy(self.env.times)}


class TrackingGymEnv(gym.Env):
    """One humanoid tracking clips of a MotionLibrary; ``reset(seed) -> (obs, info)``,
    ``step(a) -> (obs, reward, terminated, truncated, info)``; info as
    :class:`TrackingVectorEnv`'s, for the one env (python scalars)."""

    metadata = {"render_modes": []}

    def __init__(self, library, config: TrackingEnvConfig | None = None, eval_mode=False):
        self.batch = TrackingVectorEnv(TrackingEnv(library, 1, config, eval_mode=eval_mode))
        self.env = self.batch.env
        self.observation_space = self.batch.single_observation_space
        self.action_space = self.batch.single_action_space
        self._needs_reset = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self.batch.reset(seed=seed)
        self._needs_reset = False
        return obs[0], {k: v[0].item() for k, v in info.items()}

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (and after an episode ends)")
        a = np.asarray(action, dtype=np.float32).reshape(1, -1)
        obs, reward, terminated, truncated, info = self.batch.step(a)
        term, trunc = bool(terminated[0]), bool(truncated[0])
        if term or trunc:
            obs = info["final_obs"]  # the observation the episode ended on, not the reset one
            self._needs_reset = True
        out = {"reward_terms": info["reward_terms"]}
        for key in ("gt_err", "max_body_err", "diverged", "clip_id", "time"):
            out[key] = info[key][0].item()
        return obs[0], reward[0].item(), term, trunc, out
