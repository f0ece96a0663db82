"""A Gymnasium-style single-env view of :class:`TrackingEnv` (numpy in, numpy out).

``gymnasium`` is optional: when it is importable the class derives from ``gymnasium.Env`` and
has ``Box`` spaces; otherwise it has the same methods (duck-typed) and small stand-in spaces
with ``shape``, ``dtype``, ``low``, ``high``, ``sample()`` and ``contains()``.

The batched env resets ended episodes by itself; this wrapper returns the terminal observation
on the step that ends an episode (Gymnasium semantics) and keeps the already-reset state for
the next ``reset()``, which starts a fresh episode anyway (a new RSI draw).
"""

from __future__ import annotations

import numpy as np
import torch

from polymimic.env.tracking import TrackingEnv, TrackingEnvConfig

try:  # optional dependency
    import gymnasium as _gym
    from gymnasium import spaces as _spaces
except ImportError:  # pragma: no cover - exercised only without gymnasium
    _gym = None
    _spaces = None


class _Box:
    """Minimal stand-in for gymnasium.spaces.Box."""

    def __init__(self, low, high, shape, dtype=np.float32):
        self.shape = tuple(shape)
        self.dtype = np.dtype(dtype)
        self.low = np.broadcast_to(np.asarray(low, self.dtype), self.shape).copy()
        self.high = np.broadcast_to(np.asarray(high, self.dtype), self.shape).copy()
        self._rng = np.random.default_rng()

    def seed(self, seed=None):
        self._rng = np.random.default_rng(seed)

    def sample(self):
        low = np.where(np.isfinite(self.low), self.low, -1.0)
        high = np.where(np.isfinite(self.high), self.high, 1.0)
        return self._rng.uniform(low, high).astype(self.dtype)

    def contains(self, x) -> bool:
        x = np.asarray(x)
        return x.shape == self.shape and bool(np.all(x >= self.low) and np.all(x <= self.high))


def _box(low, high, shape):
    if _spaces is not None:
        return _spaces.Box(low=low, high=high, shape=shape, dtype=np.float32)
    return _Box(low, high, shape)


_Base = _gym.Env if _gym is not None else object


class TrackingGymEnv(_Base):
    """One humanoid tracking clips of a MotionLibrary; ``reset(seed) -> (obs, info)``,
    ``step(a) -> (obs, reward, terminated, truncated, info)``."""

    metadata = {"render_modes": []}

    def __init__(self, library, config: TrackingEnvConfig | None = None, eval_mode=False):
        self.env = TrackingEnv(library, 1, config, eval_mode=eval_mode)
        d = self.env.obs_dim
        self.observation_space = _box(-np.inf, np.inf, (d,))
        clip = self.env.config.action_clip
        self.action_space = _box(-clip, clip, (self.env.act_dim,))
        self._needs_reset = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if _gym is not None:
            super().reset(seed=seed)
        if seed is not None and hasattr(self.action_space, "seed"):
            self.action_space.seed(seed)
        obs = self.env.reset(seed=seed)
        self._needs_reset = False
        return obs[0].numpy().copy(), self._info_reset()

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (and after an episode ends)")
        a = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(1, -1)
        obs, reward, terminated, truncated, info = self.env.step(a)
        term, trunc = bool(terminated[0]), bool(truncated[0])
        if term or trunc:
            obs = info["final_obs"]  # the terminal observation, before the internal reset
            self._needs_reset = True
        out = {
            "reward_terms": info["reward_terms"],
            "gt_err": float(info["gt_err"][0]),
            "max_body_err": float(info["max_body_err"][0]),
            "diverged": bool(info["diverged"][0]),
            "clip_id": int(info["clip_ids"][0]),
            "time": float(info["times"][0]),
        }
        return obs[0].numpy().copy(), float(reward[0]), term, trunc, out

    def _info_reset(self) -> dict:
        return {"clip_id": int(self.env.clip_ids[0]), "time": float(self.env.times[0])}

    def close(self):
        pass
