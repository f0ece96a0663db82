"""The PPO training loop shared by stage 1 (one clip per expert) and stage 3 (all clips).

A run lives in one folder: ``config.json`` (resolved), ``checkpoints/last.pt`` and ``best.pt``
(atomic), ``metrics.csv``, ``tb/`` (TensorBoard) and ``eval.json``. ``resume=True`` continues
from ``checkpoints/last.pt`` with nothing lost beyond it.
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

import torch
from tqdm import tqdm

from polymimic.env.factory import env_device, make_env
from polymimic.errors import UserError
from polymimic.eval.evaluate import evaluate_actor
from polymimic.learn import distributed
from polymimic.learn.config import (
    TrainConfig,
    _merge,
    config_from_dict,
    config_to_dict,
    parse_override,
)
from polymimic.learn.ppo import PPO, RolloutBuffer
from polymimic.policy.checkpoint import check_obs_layout, load_checkpoint, save_checkpoint
from polymimic.policy.loader import build_actor, build_critic, env_config_of, load_policy
from polymimic.policy.networks import gaussian_log_prob
from polymimic.utils import atomic_write


class MetricsLog:
    """metrics.csv with a fixed header from the first row; truncated to a checkpoint on resume."""

    def __init__(self, path: Path, keep_until_iteration: int | None = None):
        self.path = path
        self.header: list[str] | None = None
        if path.exists() and keep_until_iteration is not None:
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))
            rows = [r for r in rows if int(float(r["iteration"])) <= keep_until_iteration]
            if rows:
                self.header = list(rows[0].keys())
                with open(path, "w", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=self.header)
                    w.writeheader()
                    w.writerows(rows)
            else:
                path.unlink()
        elif path.exists():
            path.unlink()

    def write(self, row: dict) -> None:
        new = self.header is None
        if new:
            self.header = list(row.keys())
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.header, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)


class PPOTrainer:
    def __init__(
        self,
        cfg: TrainConfig,
        run_dir: str | Path,
        resume: bool = False,
        init_checkpoint: str | Path | None = None,
        kind: str = "expert",
        show_progress: bool = True,
        overrides: list[str] | None = None,
    ):
        self.run_dir = Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.show_progress = show_progress
        last = self.ckpt_dir / "last.pt"
        state = None
        if resume:
            if not last.exists():
                raise UserError(f"{last}: nothing to resume (no checkpoint in {self.run_dir})")
            state = load_checkpoint(last)
            cfg = config_from_dict(state["config"])
            kind = state.get("kind", kind)
            for text in overrides or []:  # e.g. a longer max_iterations
                cfg = _merge(cfg, parse_override(text), f"--set {text}")
        elif last.exists():
            raise UserError(
                f"{self.run_dir}: run folder has a checkpoint; use --resume or a new --run"
            )
        self.cfg = cfg
        self.kind = kind
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        env_cfg = env_config_of(cfg)
        distributed.init_from_env(env_device(env_cfg))
        self.main = distributed.is_main()
        rank = distributed.rank()
        torch.manual_seed(cfg.seed + 1000 * rank)
        self.env = make_env(env_cfg, cfg.clips, cfg.num_envs, seed=env_cfg.seed + 1000 * rank)
        self.obs_layout = self.env.obs_layout
        obs_dim, act_dim = self.env.obs_dim, self.env.act_dim
        # built on the CPU (the same initial weights for a given seed on any device), then moved
        self.device = self.env.device
        self.actor = build_actor(cfg.policy, obs_dim, act_dim).to(self.device)
        self.critic = build_critic(cfg.policy, obs_dim).to(self.device)
        self.ppo = PPO(self.actor, self.critic, cfg.ppo)
        self.iteration = 0
        self.samples = 0
        self.wall = 0.0
        self.best: dict | None = None
        if init_checkpoint is not None:
            self._init_from(init_checkpoint)
        if state is not None:
            self._restore(state)
        self.actor.normalizer.frozen = cfg.freeze_actor_normalizer
        distributed.broadcast_module(self.actor)  # identical start on every rank
        distributed.broadcast_module(self.critic)
        if not self.main:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        cfg_json = json.dumps(config_to_dict(cfg), indent=2)
        atomic_write(self.run_dir / "config.json", lambda t: Path(t).write_text(cfg_json))
        self.metrics = MetricsLog(
            self.run_dir / "metrics.csv", self.iteration if state is not None else None
        )
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=self.iteration or None)

    # ---------------------------------------------------------------- checkpoints
    def _init_from(self, path) -> None:
        """Start from another policy's actor (stage 3 from a distilled student)."""
        init = load_policy(path)
        check_obs_layout(init.obs_layout, self.obs_layout, init.path, "this environment")
        self.actor.load_state_dict(init.actor.state_dict())
        if "critic" in init.data:
            self.critic.load_state_dict(init.data["critic"])
        else:  # no critic in a student: warm-start its normaliser from the actor's
            self.critic.normalizer.load_state_dict(self.actor.normalizer.state_dict())

    def _restore(self, state: dict) -> None:
        last = str(self.ckpt_dir / "last.pt")
        check_obs_layout(state.get("obs_layout"), self.obs_layout, last, "this environment")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.ppo.load_state_dict(state["ppo"])
        restore_progress(self, state)

    def payload(self) -> dict:
        """The checkpoint's content, every tensor on the CPU (loadable anywhere)."""
        return {
            "kind": self.kind,
            "config": config_to_dict(self.cfg),
            "clips": list(self.cfg.clips),
            "obs_layout": self.obs_layout,
            "sim": self.env.sim_info,
            "actor": _to_cpu(self.actor.state_dict()),
            "critic": _to_cpu(self.critic.state_dict()),
            "ppo": _to_cpu(self.ppo.state_dict()),
            **progress_state(self),
        }

    def save(self, name: str = "last.pt") -> Path:
        return save_checkpoint(self.ckpt_dir / name, self.payload())

    # ---------------------------------------------------------------- loop
    def collect(self, buf: RolloutBuffer, obs: torch.Tensor):
        env, actor, ppo = self.env, self.actor, self.ppo
        ep_stats = {"reward": 0.0, "terminated": 0.0, "truncated": 0.0}
        term_sums: dict[str, float] = {}
        with torch.inference_mode():
            values = ppo.value(obs)
            for _ in range(buf.rewards.shape[0]):
                actor.normalizer.update(obs)
                self.critic.normalizer.update(obs)
                mean, std = actor.act(obs)
                actions = mean + std * torch.randn_like(mean)
                logp = gaussian_log_prob(mean, std, actions)
                next_obs, reward, terminated, truncated, info = env.step(actions)
                next_values = ppo.value(next_obs)
                done = terminated | truncated
                boot_values = next_values.clone()
                if done.any() and "final_obs" in info:
                    boot_values[done] = ppo.value(info["final_obs"][done])
                buf.add(obs, actions, logp, reward, values, boot_values, terminated, done)
                # one host transfer for the three episode statistics
                r, te, tr = torch.stack(
                    [reward.mean(), terminated.float().mean(), truncated.float().mean()]
                ).tolist()
                ep_stats["reward"] += r
                ep_stats["terminated"] += te
                ep_stats["truncated"] += tr
                for k, v in info.get("reward_terms", {}).items():
                    term_sums[k] = term_sums.get(k, 0.0) + float(v)
                obs, values = next_obs, next_values
        T = buf.rewards.shape[0]
        out = {k: v / T for k, v in ep_stats.items()}
        out.update({f"r_{k}": v / T for k, v in term_sums.items()})
        return obs, out

    def evaluate(self) -> dict:
        return evaluate_actor(self.actor, env_config_of(self.cfg), self.cfg.clips)

    def _log_eval(self, row: dict, final: bool = False) -> dict:
        ev = self.evaluate()
        row.update(eval_success=ev["success"], eval_gt_err=round(ev["gt_err"], 5))
        for name, c in ev["clips"].items():
            self.tb.add_scalar(f"eval_clip/{name}_gt_err", c["gt_err"], self.iteration)
        # before the first actor update the actor is still the initial policy: not a candidate
        actor_updated = self.ppo.num_updates > self.cfg.ppo.critic_warmup_iterations
        if (final and self.best is None) or (actor_updated and improves(ev, self.best)):
            record_best(self, ev)
        return ev

    def _stop_reason(self, last_eval: dict) -> str | None:
        cfg = self.cfg
        if (
            cfg.stop_on_success
            and self.iteration % cfg.eval_every == 0
            and last_eval.get("success") == 1.0
            and last_eval.get("gt_err", 1.0) <= cfg.target_gt_err
        ):
            return "success"
        if cfg.max_samples and self.samples >= cfg.max_samples:
            return "max_samples"
        if cfg.max_minutes and self.wall >= cfg.max_minutes * 60:
            return "max_minutes"
        if self.iteration >= cfg.max_iterations:
            return "max_iterations"
        return None

    def train(self) -> dict:
        """Iterate collect -> update; rank 0 evaluates, logs and checkpoints."""
        cfg = self.cfg
        T, N = cfg.ppo.horizon, cfg.num_envs
        world = distributed.world_size()
        buf = RolloutBuffer(T, N, self.env.obs_dim, self.env.act_dim, device=self.device)
        obs = self.env.reset()
        start_wall = self.wall
        t0 = time.perf_counter()
        total = cfg.max_iterations
        if cfg.max_samples:  # the bar counts to the budget that binds first
            total = min(total, math.ceil(cfg.max_samples / (T * N * world)))
        bar = tqdm(
            total=total,
            initial=self.iteration,
            desc=f"{self.kind} {','.join(cfg.clips)[:40]}",
            disable=not (self.show_progress and self.main),
            dynamic_ncols=True,
        )
        last_eval: dict = {}
        stop_reason = self._stop_reason(last_eval)
        while stop_reason is None:
            it_start = time.perf_counter()
            buf.step = 0
            obs, roll = self.collect(buf, obs)
            t_collect = time.perf_counter() - it_start
            stats = self.ppo.update(buf)
            t_iter = time.perf_counter() - it_start
            self.iteration += 1
            self.samples += T * N * world
            self.wall = start_wall + (time.perf_counter() - t0)
            row = {
                "iteration": self.iteration,
                "samples": self.samples,
                "wall_s": round(self.wall, 2),
                "samples_per_s": round(T * N * world / t_iter, 1),
                "collect_frac": round(t_collect / t_iter, 3),
                **{k: round(v, 6) for k, v in roll.items()},
                **{k: round(v, 6) for k, v in stats.items()},
                "eval_success": "",  # filled on evaluation iterations (fixes the CSV header)
                "eval_gt_err": "",
            }
            if self.main:
                if self.iteration % cfg.eval_every == 0 or self.iteration == cfg.max_iterations:
                    last_eval = self._log_eval(row)
                for k, v in row.items():
                    if k != "iteration" and isinstance(v, int | float) and math.isfinite(v):
                        self.tb.add_scalar(k, v, self.iteration)
                self.metrics.write(row)
                if self.iteration % cfg.save_every == 0:
                    self.save()
                stop_reason = self._stop_reason(last_eval)
            stop_reason = distributed.broadcast_object(stop_reason)
            bar.update(1)
            bar.set_postfix(
                sps=f"{row['samples_per_s']:.0f}",
                rew=f"{roll['reward']:.3f}",
                succ=f"{last_eval.get('success', float('nan')):.2f}",
                gt=f"{last_eval.get('gt_err', float('nan')):.3f}",
            )
        bar.close()
        if self.main and self.best is None:  # no evaluation counted: best is the final policy
            self._log_eval({}, final=True)
        summary = {
            "stop_reason": stop_reason,
            "iteration": self.iteration,
            "samples": self.samples,
            "wall_s": round(self.wall, 1),
            "world_size": world,
            "best": self.best,
        }
        if self.main:
            self.save()
            self.tb.close()
            text = json.dumps(summary, indent=2)
            atomic_write(self.run_dir / "summary.json", lambda t: Path(t).write_text(text))
        return summary


def improves(ev: dict, best: dict | None) -> bool:
    """Higher success rate first, then lower gt_err."""
    return best is None or (ev["success"], -ev["gt_err"]) > (best["success"], -best["gt_err"])


def record_best(trainer, ev: dict) -> None:
    """Make ``ev`` the trainer's best: its summary, ``checkpoints/best.pt``, ``eval_best.json``."""
    trainer.best = {
        "iteration": trainer.iteration,
        "samples": trainer.samples,
        "wall_s": trainer.wall,
        "success": ev["success"],
        "gt_err": ev["gt_err"],
    }
    trainer.save("best.pt")
    text = json.dumps(ev, indent=2)
    atomic_write(trainer.run_dir / "eval_best.json", lambda t: Path(t).write_text(text))


def progress_state(trainer) -> dict:
    """A trainer's counters, best evaluation and random state, for its checkpoints."""
    out = {
        "iteration": trainer.iteration,
        "samples": trainer.samples,
        "wall_s": trainer.wall,
        "best": json.dumps(trainer.best) if trainer.best else "",
        "rng": torch.get_rng_state(),
    }
    if trainer.device.type == "cuda":  # actions and minibatches are drawn on the device
        out["cuda_rng"] = torch.cuda.get_rng_state(trainer.device)
    return out


def restore_progress(trainer, state: dict) -> None:
    trainer.iteration = int(state["iteration"])
    trainer.samples = int(state["samples"])
    trainer.wall = float(state.get("wall_s", 0.0))
    trainer.best = json.loads(state["best"]) if state.get("best") else None
    torch.set_rng_state(state["rng"])
    if trainer.device.type == "cuda" and "cuda_rng" in state:
        torch.cuda.set_rng_state(state["cuda_rng"], trainer.device)


def _to_cpu(obj):
    """A (nested) state dict with every tensor copied to the CPU (a no-op for CPU tensors)."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj
