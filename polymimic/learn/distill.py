"""Stage 2: distil per-clip experts into one student by behaviour cloning and DAgger.

Each iteration rolls out ``num_envs`` environments over all clips for ``horizon`` steps. During
the BC warm-up every environment is driven by its clip's expert; afterwards a share
``dagger_ratio`` of the environments is driven by the student and relabelled by the matching
expert, and the rest stays expert-driven. Every visited observation is labelled with the
expert's mean action and added to a bounded dataset (DAgger's aggregation); the student is
trained on it by the negative log-likelihood of the expert action under its Gaussian.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from polymimic.configs import apply_overrides
from polymimic.dataset import resolve_clip
from polymimic.env.factory import env_device, make_env, make_library
from polymimic.env.tracking import TrackingEnvConfig
from polymimic.errors import UserError
from polymimic.eval.evaluate import evaluate_actor
from polymimic.learn import distributed
from polymimic.learn.config import (
    DistillConfig,
    TrainConfig,
    config_to_dict,
    distill_config_from_dict,
)
from polymimic.learn.ppo import check_finite, use_bf16
from polymimic.learn.train import refuse_other_actions
from polymimic.learn.trainer import Schedule, Trainer, to_cpu
from polymimic.motion.clip import load_clip
from polymimic.policy.checkpoint import check_obs_layout
from polymimic.policy.loader import build_actor, env_config_of, load_policy
from polymimic.policy.mirrored import MirroredActor
from polymimic.policy.networks import Actor, gaussian_log_prob

MIRRORED = "mirror:"  # an expert "mirror:PATH": the mirror of PATH's policy, for a mirrored clip


def mirrored_source(clip: str) -> str:
    """The clip a mirrored clip (:func:`polymimic.motion.mirror.mirror_clip`) mirrors."""
    source = load_clip(resolve_clip(clip)).meta.get("mirrored_from")
    if not source:
        raise UserError(f"clip '{clip}' is not a mirrored clip (polymimic motions mirror)")
    return source


class ExpertBank:
    """Clip -> expert actor (each with its own normaliser); labels mixed batches per expert."""

    def __init__(self, experts: dict[str, Actor], obs_layout: dict, envs: dict | None = None):
        self.clip_names = list(experts)
        self.experts = [experts[c] for c in self.clip_names]
        self.obs_layout = obs_layout
        self.envs = envs or {}  # clip -> the TrackingEnvConfig its expert was trained with
        # each expert's own action clip: a student that may clip wider still sees its labels
        # and its driven actions as the expert's env would have applied them
        clips = [self.envs[c].action_clip if c in self.envs else math.inf for c in self.clip_names]
        self.action_clips = torch.tensor(clips)
        for e in self.experts:
            e.eval()

    @classmethod
    def from_checkpoints(cls, paths: dict[str, str | Path]) -> ExpertBank:
        """``paths``: clip -> expert checkpoint, or ``mirror:<checkpoint>`` for a mirrored clip
        (taught by the mirror of the expert of the clip it mirrors)."""
        experts, envs, first = {}, {}, None
        for clip, spec in paths.items():
            mirrored = isinstance(spec, str) and spec.startswith(MIRRORED)
            path = spec[len(MIRRORED) :] if mirrored else spec
            if path is None or not Path(path).is_file():
                raise UserError(f"no expert checkpoint for clip '{clip}' (looked for {path})")
            expert = load_policy(path)
            taught = mirrored_source(clip) if mirrored else clip
            if taught not in expert.clips:
                raise UserError(f"{path}: expert was trained on {expert.clips}, not '{taught}'")
            if first is None:
                first = expert
            check_obs_layout(expert.obs_layout, first.obs_layout, str(path), f"expert {first.path}")
            num_future = expert.trained_env_config.num_future
            experts[clip] = MirroredActor(expert.actor, num_future) if mirrored else expert.actor
            envs[clip] = expert.trained_env_config
        return cls(experts, first.obs_layout, envs)

    def check_env(self, env: TrackingEnvConfig) -> None:
        """Experts label the student's states with their own actions: each must have been
        trained on this physics and mean the same PD target by the same action, and the
        student must be able to output the largest action an expert's env takes."""
        sim = env.sim
        for clip, theirs in self.envs.items():
            if not sim.same_physics(theirs.sim):
                raise UserError(
                    f"the expert for '{clip}' was trained at {theirs.sim.physics_text()}, this "
                    f"distillation runs at {sim.physics_text()}: retrain the expert, or set "
                    "env.sim.timestep/substeps/armature/torque_limit to its values"
                )
            if theirs.action_rule != env.action_rule:
                raise UserError(
                    f"the expert for '{clip}' acts by {theirs.action_text()}, this "
                    f"distillation's env by {env.action_text()}: set env.action_mode and its "
                    "scale to the expert's"
                )
            if theirs.action_clip > env.action_clip:
                raise UserError(
                    f"the expert for '{clip}' acts up to +-{theirs.action_clip:g}, this "
                    f"distillation's env clips at +-{env.action_clip:g}: set env.action_clip "
                    f"to at least {theirs.action_clip:g}"
                )

    def to(self, device: str | torch.device) -> ExpertBank:
        self.experts = [e.to(device) for e in self.experts]
        self.action_clips = self.action_clips.to(device)
        return self

    def clamp(self, actions: torch.Tensor, clip_ids: torch.Tensor) -> torch.Tensor:
        """``actions`` limited, row by row, to the action clip of the row's expert."""
        bound = self.action_clips[clip_ids][:, None]
        return actions.clamp(-bound, bound)

    @torch.no_grad()
    def label(self, obs: torch.Tensor, clip_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean action and std of the matching expert for each row (clip_ids index clip_names)."""
        mean = torch.empty(obs.shape[0], self.experts[0].act_dim, device=obs.device)
        std = torch.empty_like(mean)
        for i, expert in enumerate(self.experts):
            rows = (clip_ids == i).nonzero(as_tuple=True)[0]
            if rows.numel():
                m, s = expert.act(obs[rows])
                mean[rows], std[rows] = m, s
        return self.clamp(mean, clip_ids), std


class DistillTrainer(Trainer):
    """Rolls out, labels, aggregates and fits; data-parallel under ``torchrun`` like PPOTrainer.

    Each rank owns its environments and its own aggregation dataset; gradients are averaged and
    normaliser moments merged across ranks; rank 0 evaluates, logs and checkpoints.
    ``resume=True`` continues from ``checkpoints/last.pt`` (student, optimiser, counters, wall
    time, best); the aggregation dataset is not checkpointed (gigabytes) and refills from the
    resumed student's rollouts. ``init_checkpoint`` starts the student from another
    policy's actor (weights and normaliser): a refresh of a released student after some of its
    experts improved, without the BC warm-up of a student from random weights.
    """

    bar_metrics = {"nll": "nll"}

    def __init__(
        self,
        cfg: DistillConfig | None,
        run_dir: str | Path,
        show_progress: bool = True,
        resume: bool = False,
        overrides: list[str] | None = None,
        init_checkpoint: str | Path | None = None,
    ):
        super().__init__(run_dir, show_progress)
        state = self._resume_state(resume)
        # the warm start's path, kept in every checkpoint of the run (also after a resume)
        self.init_checkpoint = str(init_checkpoint or (state or {}).get("init_checkpoint", ""))
        if state is not None:
            config = distill_config_from_dict(json.loads(state["distill_config"]))
            cfg = apply_overrides(config, overrides)  # e.g. a longer max_minutes
        cfg.validate()
        self.cfg = cfg
        self.bank = ExpertBank.from_checkpoints({c: cfg.experts[c] for c in cfg.clips})
        self.train_cfg = self._as_train_config()
        env_cfg = env_config_of(self.train_cfg)
        self.bank.check_env(env_cfg)
        seed_offset = self._init_process(env_device(env_cfg), cfg.threads, cfg.seed)
        library = make_library(env_cfg, cfg.clips, cfg.clip_weights)
        self.env = make_env(env_cfg, library, cfg.num_envs, seed=env_cfg.seed + seed_offset)
        check_obs_layout(self.bank.obs_layout, self.env.obs_layout, "the experts",
                         "the distillation environment")  # fmt: skip
        self.device = self.env.device
        self.bank.to(self.device)
        # built on the CPU (the same initial weights for a seed on any device), then moved
        self.student = build_actor(cfg.policy, self.env.obs_dim, self.env.act_dim)
        if init_checkpoint is not None:
            self._init_from(init_checkpoint, env_cfg)
        self.student.to(self.device)
        self.opt = torch.optim.Adam(self.student.net.parameters(), lr=cfg.lr)
        self.bf16 = use_bf16(cfg.bf16, self.device)
        d = cfg.dataset_size
        self.data_obs = torch.zeros(d, self.env.obs_dim, device=self.device)
        self.data_act = torch.zeros(d, self.env.act_dim, device=self.device)
        self.data_n = 0
        self.data_ptr = 0
        if state is not None:
            self._resume(state)
        distributed.broadcast_module(self.student)
        self._open_run_folder(resumed=state is not None)

    def _init_from(self, path: str | Path, env_cfg: TrackingEnvConfig) -> None:
        init = load_policy(path)
        check_obs_layout(init.obs_layout, self.env.obs_layout, init.path, "this distillation")
        refuse_other_actions(init.trained_env_config, env_cfg, init.path)

        def arch(p):
            return list(p.actor_hidden), p.activation

        if arch(self.cfg.policy) != arch(init.policy_config):
            raise UserError(
                f"{init.path} has an actor of {arch(init.policy_config)} (hidden units, "
                f"activation), this student {arch(self.cfg.policy)}: set policy.actor_hidden "
                "and policy.activation to match"
            )
        self.student.load_state_dict(init.actor.state_dict())  # weights, normaliser, std

    @property
    def schedule(self) -> Schedule:
        c = self.cfg  # no sample budget or success rule in distillation
        return Schedule(c.max_iterations, c.eval_every, c.save_every, max_minutes=c.max_minutes)

    @property
    def samples_per_rank_iteration(self) -> int:
        return self.cfg.num_envs * self.cfg.horizon

    @property
    def progress_label(self) -> str:
        return f"distill r={self.cfg.dagger_ratio:g}"

    def _as_train_config(self) -> TrainConfig:
        c = self.cfg
        return TrainConfig(
            clips=tuple(c.clips),
            num_envs=c.num_envs,
            env=c.env,
            policy=c.policy,
            seed=c.seed,
        )

    def restore(self, state: dict) -> None:
        self.student.load_state_dict(state["actor"])
        self.opt.load_state_dict(state["opt"])

    def _add(self, obs: torch.Tensor, act: torch.Tensor) -> None:
        n = obs.shape[0]
        d = self.data_obs.shape[0]
        idx = (torch.arange(n, device=self.device) + self.data_ptr) % d
        self.data_obs[idx] = obs
        self.data_act[idx] = act
        self.data_ptr = (self.data_ptr + n) % d
        self.data_n = min(self.data_n + n, d)

    def student_share(self) -> float:
        return 0.0 if self.iteration < self.cfg.warmup_iterations else self.cfg.dagger_ratio

    def progress(self) -> float:
        """Share of the budget used: iterations or wall time, whichever is further."""
        cfg = self.cfg
        frac = self.iteration / max(cfg.max_iterations, 1)
        if cfg.max_minutes:
            frac = max(frac, self.wall / (cfg.max_minutes * 60))
        return min(frac, 1.0)

    def current_lr(self) -> float:
        return self.cfg.lr * (1.0 - (1.0 - self.cfg.lr_final_frac) * self.progress())

    @torch.no_grad()
    def collect(self, obs: torch.Tensor) -> tuple[torch.Tensor, dict]:
        n = self.cfg.num_envs
        n_student = int(round(self.student_share() * n))
        student_env = torch.arange(n, device=self.device) < n_student
        reward_sum = torch.zeros((), device=self.device)
        for _ in range(self.cfg.horizon):
            self.student.normalizer.update(obs)
            label, expert_std = self.bank.label(obs, self.env.clip_ids)
            self._add(obs, label)
            noisy = label + expert_std * torch.randn_like(label)
            expert_action = self.bank.clamp(noisy, self.env.clip_ids)
            if n_student:
                mean, std = self.student.act(obs)
                if self.cfg.student_samples_actions:
                    mean = mean + std * torch.randn_like(mean)
                action = torch.where(student_env[:, None], mean, expert_action)
            else:
                action = expert_action
            if self.cfg.action_noise:
                action = action + self.cfg.action_noise * torch.randn_like(action)
            obs, reward, _, _, _ = self.env.step(action)
            reward_sum += reward.mean()
        return obs, {
            "reward": reward_sum.item() / self.cfg.horizon,
            "student_share": n_student / n,
        }

    def update(self) -> dict:
        cfg = self.cfg
        lr = self.current_lr()
        for g in self.opt.param_groups:
            g["lr"] = lr
        params = list(self.student.net.parameters())
        losses, mses = [], []
        for _ in range(cfg.updates_per_iteration):
            idx = torch.randint(
                0, self.data_n, (min(cfg.batch_size, self.data_n),), device=self.device
            )
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
                mean, std = self.student.act(self.data_obs[idx])
            mean, std = mean.float(), std.float()  # the loss in fp32
            target = self.data_act[idx]
            nll = -gaussian_log_prob(mean, std, target).mean()
            self.opt.zero_grad(set_to_none=True)
            nll.backward()
            distributed.average_gradients(params)
            torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            self.opt.step()
            losses.append(nll.detach())
            mses.append((mean - target).pow(2).mean().detach())
        with torch.no_grad():  # one check (one sync) per iteration; finite but huge weights
            actions = self.student.act(self.data_obs[idx])[0]  # overflow: their actions too
            weights = self.student.state_dict().values()
            check_finite("distillation loss, student weights or actions",
                         [*losses, *weights, actions])  # fmt: skip
        nll, mse = torch.stack(losses).mean().item(), torch.stack(mses).mean().item()
        return {"nll": nll, "action_mse": mse, "lr": lr}

    def summary_extras(self) -> dict:
        return {"update_precision": "bf16" if self.bf16 else "fp32"}  # bf16=none decides

    def evaluate(self) -> dict:
        return evaluate_actor(
            self.student, env_config_of(self.train_cfg), self.cfg.clips, trials=self.cfg.eval_trials
        )

    def payload(self) -> dict:
        return {
            "kind": "student",
            "config": config_to_dict(self.train_cfg),
            "distill_config": json.dumps(config_to_dict(self.cfg)),
            "clips": list(self.cfg.clips),
            "obs_layout": self.env.obs_layout,
            "sim": self.env.sim_info,
            **({"init_checkpoint": self.init_checkpoint} if self.init_checkpoint else {}),
            "actor": to_cpu(self.student.state_dict()),
            "opt": to_cpu(self.opt.state_dict()),
        }

    def iterate(self, obs: torch.Tensor) -> tuple[torch.Tensor, dict]:
        obs, roll = self.collect(obs)
        return obs, {**roll, **self.update()}
