"""From a checkpoint to a policy ready to run, and the env settings it was trained with.

:func:`load_policy` is the one way a checkpoint becomes a policy (``polymimic eval``, render,
view, export, demo, distillation's experts, fine-tuning): it loads and validates the file,
checks its observation layout against this code's environment once, builds the actor and
knows the env settings, so it can build environments for the policy on any backend.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import torch

from polymimic import humanoid
from polymimic.configs import from_dict, to_dict
from polymimic.env import observations
from polymimic.env.factory import make_env
from polymimic.env.tracking import TrackingEnv, TrackingEnvConfig
from polymimic.errors import UserError
from polymimic.policy.checkpoint import check_obs_layout, check_state_dict, load_checkpoint
from polymimic.policy.networks import Actor, Critic, PolicyConfig
from polymimic.sim.base import sim_config_of


def build_actor(policy_cfg: PolicyConfig, obs_dim: int, act_dim: int) -> Actor:
    p = policy_cfg
    return Actor(
        obs_dim, act_dim, tuple(p.actor_hidden), p.activation, p.action_std, p.init_output_scale
    )


def build_critic(policy_cfg: PolicyConfig, obs_dim: int) -> Critic:
    return Critic(obs_dim, tuple(policy_cfg.critic_hidden), policy_cfg.activation)


def env_config_of(train_cfg, recorded_sim: dict | None = None) -> TrackingEnvConfig:
    """THE conversion of a run's config (a TrainConfig or DistillConfig, or the dict a
    checkpoint stores, whose ``env`` may list only the fields that differ from the defaults) to
    the TrackingEnvConfig its envs run with: its ``env`` section, seeded by the run's seed.
    Physics settings the config does not record come from ``recorded_sim`` (the checkpoint's
    ``sim`` block) and then from the settings of their day (:func:`sim_config_of`), never from
    today's defaults."""
    d = train_cfg if isinstance(train_cfg, dict) else to_dict(train_cfg)
    env_d = dict(d.get("env") or {})
    sim = sim_config_of(env_d.pop("sim", None), recorded_sim)
    env = from_dict(TrackingEnvConfig, env_d, "config.env")
    return dataclasses.replace(env, seed=int(d.get("seed", 0)), sim=sim)


def policy_config_of(train_cfg) -> PolicyConfig:
    """The PolicyConfig of a run's config (a config object or its checkpoint dict)."""
    d = train_cfg if isinstance(train_cfg, dict) else to_dict(train_cfg)
    return from_dict(PolicyConfig, dict(d.get("policy") or {}), "config.policy")


def on_backend(
    env_cfg: TrackingEnvConfig, backend: str | None = None, device: str | None = None
) -> TrackingEnvConfig:
    """A copy of env_cfg on ``backend`` (None: its own) and ``device``. A backend other than
    its own starts from that backend's default device (e.g. "cpu" for a warp/CUDA policy)."""
    out = copy.deepcopy(env_cfg)
    if backend is not None and backend != out.backend:
        out = dataclasses.replace(out, backend=backend, device=None)  # validates the backend
    if device is not None:
        out.device = device
    return out


@dataclass
class Policy:
    """A checkpoint's actor ready to run: ``actor.act(obs) -> (mean, std)`` on raw
    observations, in eval mode, on the CPU (the evaluation moves a copy to the env's device)."""

    actor: Actor
    trained_env_config: TrackingEnvConfig  # the env settings it was trained with
    policy_config: PolicyConfig
    clips: list[str]
    kind: str  # "expert", "student", "finetune", "scratch" (or "")
    data: dict  # the checkpoint dict (config, clips, obs_layout, sim, weights, ...)
    path: str = ""
    backend: str | None = None  # the physics its envs run on (None: the one it trained on)
    device: str | None = None  # their device (None: see on_backend)

    @property
    def obs_layout(self) -> dict:
        return self.data["obs_layout"]

    def env_config(self, backend: str | None = None) -> TrackingEnvConfig:
        """The settings of this policy's envs: as trained, on ``backend`` (default: the
        policy's ``backend``) and its device; a new copy on every call."""
        return on_backend(self.trained_env_config, backend or self.backend, self.device)

    def make_env(
        self,
        clips=None,
        num_envs: int | None = None,
        eval_mode: bool = True,
        backend: str | None = None,
        eval_clip_ids=None,
    ) -> TrackingEnv:
        """An env with this policy's settings on ``clips`` (default: its own; names, paths or
        Clips), ``num_envs`` (default: one per clip), in eval mode unless told otherwise."""
        clips = list(self.clips if clips is None else clips)
        n = len(clips) if num_envs is None else num_envs
        return make_env(self.env_config(backend), clips, n, eval_mode, eval_clip_ids=eval_clip_ids)


def load_policy(path_or_policy, backend: str | None = None, device: str | None = None) -> Policy:
    """A :class:`Policy` from a checkpoint path whose envs run on ``backend`` ("cpu" or "warp";
    None: the one it trained on) and ``device``. A Policy passed in is returned as it is, or as
    a copy (sharing the actor) on the backend and device asked for."""
    if isinstance(path_or_policy, Policy):
        if backend is None and device is None:
            return path_or_policy
        return dataclasses.replace(
            path_or_policy,
            backend=backend or path_or_policy.backend,
            device=device or path_or_policy.device,
        )
    path = str(path_or_policy)
    data = load_checkpoint(path)  # structure, types, JSON, finiteness, checksum, humanoid
    config = data["config"]
    try:
        env_cfg = env_config_of(config, data.get("sim"))
        policy_cfg = policy_config_of(config)
    except (TypeError, ValueError, UserError) as e:
        raise UserError(f"{path}: not a polymimic checkpoint: bad config ({e})") from None
    state = data["actor"]
    if len(policy_cfg.actor_hidden) >= len(state):  # each layer adds a weight and a bias
        raise UserError(
            f"{path}: not a polymimic checkpoint: its config has {len(policy_cfg.actor_hidden)}"
            f" hidden layers, its actor only {len(state)} tensors"
        )
    layout = observations.obs_layout(env_cfg.num_future)
    check_obs_layout(data["obs_layout"], layout, path, "this environment")
    obs_dim = int(layout["obs_dim"])
    with torch.device("meta"):  # the shapes the config implies, nothing allocated
        expected = build_actor(policy_cfg, obs_dim, humanoid.NUM_DOF).state_dict()
    check_state_dict(path, "actor", state, expected)
    actor = build_actor(policy_cfg, obs_dim, humanoid.NUM_DOF)
    actor.load_state_dict(state)
    actor.eval()
    clips = data.get("clips") or config.get("clips") or []
    if not isinstance(clips, list) or not all(isinstance(c, str) for c in clips):
        raise UserError(f"{path}: not a polymimic checkpoint: its clips are {type(clips).__name__}")
    policy = Policy(
        actor, env_cfg, policy_cfg, clips, str(data.get("kind", "")), data, path, backend, device
    )
    if backend is not None:
        policy.env_config()  # an unknown backend fails here, before any work
    return policy
