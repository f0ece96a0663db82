"""Stage 2: distil per-clip experts into one student by behaviour cloning and DAgger.

Each iteration rolls out ``num_envs`` environments over all clips for ``horizon`` steps. During
the BC warm-up every environment is driven by its clip's expert; afterwards a share
``dagger_ratio`` of the environments is driven by the student and relabelled by the matching
expert, and the rest stays expert-driven. Every visited observation is labelled with the
expert's mean action and added to a bounded dataset (DAgger's aggregation); the student is
trained on it by the negative log-likelihood of the expert action under its Gaussian.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from polymimic.env.factory import env_device, make_env
from polymimic.errors import UserError
from polymimic.eval.evaluate import evaluate_actor
from polymimic.learn import distributed
from polymimic.learn.config import TrainConfig, _merge, config_to_dict, parse_override
from polymimic.learn.train import (
    MetricsLog,
    _to_cpu,
    improves,
    progress_state,
    record_best,
    restore_progress,
)
from polymimic.policy.checkpoint import check_obs_layout, load_checkpoint, save_checkpoint
from polymimic.policy.loader import build_actor, env_config_of, load_policy
from polymimic.policy.networks import Actor, PolicyConfig, gaussian_log_prob
from polymimic.utils import atomic_write


class ExpertBank:
    """Clip -> expert actor (each with its own normaliser); labels mixed batches per expert."""

    def __init__(self, experts: dict[str, Actor], obs_layout: dict):
        self.clip_names = list(experts)
        self.experts = [experts[c] for c in self.clip_names]
        self.obs_layout = obs_layout
        for e in self.experts:
            e.eval()

    @classmethod
    def from_checkpoints(cls, paths: dict[str, str | Path]) -> ExpertBank:
        experts, first = {}, None
        for clip, path in paths.items():
            if path is None or not Path(path).is_file():
                raise UserError(f"no expert checkpoint for clip '{clip}' (looked for {path})")
            expert = load_policy(path)
            if clip not in expert.clips:
                raise UserError(f"{path}: expert was trained on {expert.clips}, not '{clip}'")
            if first is None:
                first = expert
            check_obs_layout(expert.obs_layout, first.obs_layout, str(path), f"expert {first.path}")
            experts[clip] = expert.actor
        return cls(experts, first.obs_layout)

    def to(self, device: str | torch.device) -> ExpertBank:
        self.experts = [e.to(device) for e in self.experts]
        return self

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
        return mean, std


@dataclass
class DistillConfig:
    clips: tuple[str, ...] = ("walk",)
    experts: dict = field(default_factory=dict)  # clip -> checkpoint path
    num_envs: int = 512
    horizon: int = 32
    warmup_iterations: int = 100  # pure BC (all expert-driven)
    max_iterations: int = 1000
    dagger_ratio: float = 0.75  # share of student-driven (relabelled) envs after the warm-up
    student_samples_actions: bool = True  # student-driven envs sample from its Gaussian
    dataset_size: int = 1_000_000  # most recent labelled samples kept (aggregation)
    epochs: int = 2  # passes over a slice of the dataset per iteration
    batch_size: int = 4096
    updates_per_iteration: int = 8
    lr: float = 3e-4
    lr_final_frac: float = 1.0  # linear decay to lr * this by the end of the budget (1: constant)
    max_grad_norm: float = 1.0
    eval_every: int = 25
    save_every: int = 25
    max_minutes: float = 0.0
    seed: int = 0
    threads: int = 0  # torch threads (0: leave torch's default)
    env: dict = field(default_factory=dict)
    policy: PolicyConfig = field(default_factory=PolicyConfig)

    def validate(self) -> None:
        if not 0.0 <= self.dagger_ratio <= 1.0:
            raise UserError(f"dagger_ratio must be in [0, 1], got {self.dagger_ratio}")
        if not 0.0 < self.lr_final_frac <= 1.0:
            raise UserError(f"lr_final_frac must be in (0, 1], got {self.lr_final_frac}")
        missing = [c for c in self.clips if c not in self.experts]
        if missing:
            raise UserError(f"no expert given for clip(s): {', '.join(missing)}")


def distill_config_from_dict(d: dict) -> DistillConfig:
    d = dict(d)
    d["clips"] = tuple(d.get("clips", ()))
    return _merge(DistillConfig(), d, "distill config")


DISTILL_PRESETS: dict[str, dict] = {
    "cpu": {
        "num_envs": 512, "horizon": 16, "warmup_iterations": 100, "max_iterations": 1000,
        "eval_every": 25, "env": {"action_mode": "residual", "num_future": 2},
        "policy": {"actor_hidden": (512, 256), "critic_hidden": (512, 256), "action_std": 0.1},
    },
    "paper": {
        "num_envs": 4096, "horizon": 32, "warmup_iterations": 1000, "max_iterations": 10000,
        "eval_every": 100, "lr": 2e-5, "env": {"action_mode": "absolute", "num_future": 2},
    },
    "smoke": {
        "num_envs": 8, "horizon": 4, "warmup_iterations": 1, "max_iterations": 2,
        "eval_every": 1, "save_every": 1, "batch_size": 32, "updates_per_iteration": 1,
        "dataset_size": 1024, "env": {"num_future": 1},
        "policy": {"actor_hidden": (32,), "critic_hidden": (32,)},
    },
}  # fmt: skip


class DistillTrainer:
    """Rolls out, labels, aggregates and fits; data-parallel under ``torchrun`` like PPOTrainer.

    Each rank owns its environments and its own aggregation dataset; gradients are averaged and
    normaliser moments merged across ranks; rank 0 evaluates, logs and checkpoints.
    ``resume=True`` continues from ``checkpoints/last.pt`` (student, optimiser, counters, wall
    time, best); the aggregation dataset is not checkpointed (gigabytes) and refills from the
    resumed student's rollouts.
    """

    def __init__(
        self,
        cfg: DistillConfig | None,
        run_dir: str | Path,
        show_progress: bool = True,
        resume: bool = False,
        overrides: list[str] | None = None,
    ):
        self.run_dir = Path(run_dir)
        last = self.run_dir / "checkpoints" / "last.pt"
        state = None
        if resume:
            if not last.exists():
                raise UserError(f"{last}: nothing to resume (no checkpoint in {self.run_dir})")
            state = load_checkpoint(last)
            cfg = distill_config_from_dict(json.loads(state["distill_config"]))
            for text in overrides or []:  # e.g. a longer max_minutes
                cfg = _merge(cfg, parse_override(text), f"--set {text}")
        elif last.exists():
            raise UserError(
                f"{self.run_dir}: run folder has a checkpoint; use --resume or a new --run"
            )
        cfg.validate()
        self.cfg = cfg
        self.show_progress = show_progress
        self.bank = ExpertBank.from_checkpoints({c: cfg.experts[c] for c in cfg.clips})
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.train_cfg = self._as_train_config()
        env_cfg = env_config_of(self.train_cfg)
        distributed.init_from_env(env_device(env_cfg))
        self.main = distributed.is_main()
        rank = distributed.rank()
        torch.manual_seed(cfg.seed + 1000 * rank)
        self.env = make_env(env_cfg, cfg.clips, cfg.num_envs, seed=env_cfg.seed + 1000 * rank)
        check_obs_layout(self.bank.obs_layout, self.env.obs_layout, "the experts",
                         "the distillation environment")  # fmt: skip
        self.device = self.env.device
        self.bank.to(self.device)
        # built on the CPU (the same initial weights for a seed on any device), then moved
        self.student = build_actor(cfg.policy, self.env.obs_dim, self.env.act_dim)
        self.student.to(self.device)
        self.opt = torch.optim.Adam(self.student.net.parameters(), lr=cfg.lr)
        d = cfg.dataset_size
        self.data_obs = torch.zeros(d, self.env.obs_dim, device=self.device)
        self.data_act = torch.zeros(d, self.env.act_dim, device=self.device)
        self.data_n = 0
        self.data_ptr = 0
        self.iteration = 0
        self.samples = 0
        self.wall = 0.0
        self.best: dict | None = None
        if state is not None:
            self._restore(state)
        distributed.broadcast_module(self.student)
        if not self.main:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        text = json.dumps(config_to_dict(cfg), indent=2, default=str)
        atomic_write(self.run_dir / "config.json", lambda t: Path(t).write_text(text))
        self.metrics = MetricsLog(
            self.run_dir / "metrics.csv", self.iteration if state is not None else None
        )

    def _as_train_config(self) -> TrainConfig:
        c = self.cfg
        return TrainConfig(
            clips=tuple(c.clips),
            num_envs=c.num_envs,
            env=dict(c.env),
            policy=copy.deepcopy(c.policy),
            seed=c.seed,
        )

    def _restore(self, state: dict) -> None:
        last = str(self.run_dir / "checkpoints" / "last.pt")
        check_obs_layout(state.get("obs_layout"), self.env.obs_layout, last, "this environment")
        self.student.load_state_dict(state["actor"])
        self.opt.load_state_dict(state["opt"])
        restore_progress(self, state)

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
            expert_action = label + expert_std * torch.randn_like(label)
            if n_student:
                mean, std = self.student.act(obs)
                if self.cfg.student_samples_actions:
                    mean = mean + std * torch.randn_like(mean)
                action = torch.where(student_env[:, None], mean, expert_action)
            else:
                action = expert_action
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
            mean, std = self.student.act(self.data_obs[idx])
            target = self.data_act[idx]
            nll = -gaussian_log_prob(mean, std, target).mean()
            self.opt.zero_grad(set_to_none=True)
            nll.backward()
            distributed.average_gradients(params)
            torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            self.opt.step()
            losses.append(nll.detach())
            mses.append((mean - target).pow(2).mean().detach())
        nll, mse = torch.stack(losses).mean().item(), torch.stack(mses).mean().item()
        return {"nll": nll, "action_mse": mse, "lr": lr}

    def evaluate(self) -> dict:
        return evaluate_actor(self.student, env_config_of(self.train_cfg), self.cfg.clips)

    def save(self, name: str) -> Path:
        payload = {
            "kind": "student",
            "config": config_to_dict(self.train_cfg),
            "distill_config": json.dumps(config_to_dict(self.cfg), default=str),
            "clips": list(self.cfg.clips),
            "obs_layout": self.env.obs_layout,
            "sim": self.env.sim_info,
            "actor": _to_cpu(self.student.state_dict()),
            "opt": _to_cpu(self.opt.state_dict()),
            **progress_state(self),
        }
        return save_checkpoint(self.run_dir / "checkpoints" / name, payload)

    def _log_eval(self, row: dict) -> dict:
        ev = self.evaluate()
        row.update(eval_success=ev["success"], eval_gt_err=round(ev["gt_err"], 5))
        if improves(ev, self.best):
            record_best(self, ev)
        return ev

    def _stop_reason(self) -> str | None:
        if self.cfg.max_minutes and self.wall >= self.cfg.max_minutes * 60:
            return "max_minutes"
        if self.iteration >= self.cfg.max_iterations:
            return "max_iterations"
        return None

    def train(self) -> dict:
        cfg = self.cfg
        world = distributed.world_size()
        obs = self.env.reset()
        start_wall, t0 = self.wall, time.perf_counter()
        last_eval: dict = {}
        bar = tqdm(
            total=cfg.max_iterations,
            initial=self.iteration,
            desc=f"distill r={cfg.dagger_ratio:g}",
            disable=not (self.show_progress and self.main),
            dynamic_ncols=True,
        )
        stop = self._stop_reason()
        while stop is None:
            it0 = time.perf_counter()
            obs, roll = self.collect(obs)
            stats = self.update()
            self.iteration += 1
            self.samples += cfg.num_envs * cfg.horizon * world
            self.wall = start_wall + (time.perf_counter() - t0)
            row = {
                "iteration": self.iteration,
                "samples": self.samples,
                "wall_s": round(self.wall, 2),
                "samples_per_s": round(
                    cfg.num_envs * cfg.horizon * world / (time.perf_counter() - it0), 1
                ),
                **roll,
                **stats,
                "eval_success": "",
                "eval_gt_err": "",
            }
            if self.main:
                if self.iteration % cfg.eval_every == 0 or self.iteration == cfg.max_iterations:
                    last_eval = self._log_eval(row)
                self.metrics.write(row)
                if self.iteration % cfg.save_every == 0:
                    self.save("last.pt")
                stop = self._stop_reason()
            stop = distributed.broadcast_object(stop)  # wall clocks differ across ranks
            bar.update(1)
            bar.set_postfix(
                nll=f"{stats['nll']:.2f}", succ=f"{last_eval.get('success', math.nan):.2f}"
            )
        bar.close()
        summary = {
            "stop_reason": stop,
            "iteration": self.iteration,
            "samples": self.samples,
            "wall_s": round(self.wall, 1),
            "world_size": world,
            "best": self.best,
        }
        if self.main:
            self.save("last.pt")
            text = json.dumps(summary, indent=2)
            atomic_write(self.run_dir / "summary.json", lambda t: Path(t).write_text(text))
        return summary
