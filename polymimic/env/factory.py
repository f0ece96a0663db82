"""A TrackingEnv from its settings and clips: the one factory of training, evaluation and tools."""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch

from polymimic.dataset import resolve_clip
from polymimic.env.tracking import TrackingEnv, TrackingEnvConfig
from polymimic.motion.clip import Clip, load_clip
from polymimic.motion.library import MotionLibrary


def env_device(env_cfg: TrackingEnvConfig) -> torch.device:
    """The device an env of these settings (and so its learner) runs on: cpu for the cpu
    backend, the resolved warp device (``cuda:<LOCAL_RANK>`` by default) for the warp backend."""
    if env_cfg.backend != "warp":
        return torch.device("cpu")
    from polymimic.sim.warp import resolve_device  # imports warp only when asked for

    return torch.device(resolve_device(env_cfg.device))


def make_library(
    env_cfg: TrackingEnvConfig,
    clips: Sequence[str | Clip] | MotionLibrary,
    weights: Sequence[float] | None = None,
) -> MotionLibrary:
    """The MotionLibrary of ``clips`` (dataset names, clip file paths or Clips) on the device of
    envs of these settings (the simulator's), sampling clips by ``weights`` (default: equally);
    a MotionLibrary passed in is returned as it is."""
    if isinstance(clips, MotionLibrary):
        return clips
    loaded = [c if isinstance(c, Clip) else load_clip(resolve_clip(str(c))) for c in clips]
    return MotionLibrary(loaded, device=env_device(env_cfg), weights=weights or None)


def make_env(
    env_cfg: TrackingEnvConfig,
    clips: Sequence[str | Clip] | MotionLibrary,
    num_envs: int,
    eval_mode: bool = False,
    seed: int | None = None,
    eval_clip_ids: torch.Tensor | None = None,
) -> TrackingEnv:
    """A TrackingEnv with ``num_envs`` envs on ``clips`` (dataset names, clip file paths or
    Clips; or a MotionLibrary on the env's device). ``seed`` replaces ``env_cfg.seed``;
    ``eval_clip_ids`` (eval mode): the clip of each env (default env i -> clip i mod #clips).
    ``env_cfg`` itself is not changed."""
    env_cfg = copy.deepcopy(env_cfg)
    if seed is not None:
        env_cfg.seed = int(seed)
    if env_cfg.backend == "warp":
        env_cfg.device = str(env_device(env_cfg))
    library = make_library(env_cfg, clips)
    return TrackingEnv(
        library, num_envs=num_envs, config=env_cfg, eval_mode=eval_mode, eval_clip_ids=eval_clip_ids
    )
