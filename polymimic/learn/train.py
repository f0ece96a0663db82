"""PPO training: stage 1 (one clip per expert) and stage 3 (all clips, from a student).

The run folder, resume, budgets and logs are learn/trainer.py's; this module builds the actor,
critic and environment, collects rollouts and updates.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch

from polymimic.configs import apply_overrides
from polymimic.env.factory import env_device, make_env, make_library
from polymimic.env.tracking import TrackingEnvConfig
from polymimic.errors import UserError
from polymimic.eval.evaluate import evaluate_actor
from polymimic.learn import distributed
from polymimic.learn.config import TrainConfig, config_from_dict, config_to_dict
from polymimic.learn.ppo import PPO, RolloutBuffer
from polymimic.learn.trainer import Schedule, Trainer, to_cpu
from polymimic.policy.checkpoint import check_obs_layout
from polymimic.policy.loader import build_actor, build_critic, env_config_of, load_policy
from polymimic.policy.networks import gaussian_log_prob, update_normalizers


def refuse_other_actions(theirs: TrackingEnvConfig, mine: TrackingEnvConfig, what) -> None:
    """A policy trained on ``theirs`` must not run on ``mine`` if its actions would mean
    other PD targets there."""
    if theirs.action_rule != mine.action_rule:
        raise UserError(
            f"{what} acts by {theirs.action_text()}, this run's env by {mine.action_text()}: "
            "its actor would drive other PD targets"
        )


class PPOTrainer(Trainer):
    """PPO from scratch (stage 1, one clip per expert) or from a policy (stage 3, all clips)."""

    bar_metrics = {"rew": "reward"}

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
        super().__init__(run_dir, show_progress)
        state = self._resume_state(resume)
        if state is not None:
            saved = config_from_dict(state["config"])
            cfg = apply_overrides(saved, overrides)
            # the resumed actor (and its KL anchor) keep acting as they were trained to
            last = self.ckpt_dir / "last.pt"
            refuse_other_actions(env_config_of(saved), env_config_of(cfg), last)
            kind = state.get("kind", kind)
        self.cfg = cfg
        self.kind = kind
        # the warm start's path, kept in every checkpoint of the run (also after a resume)
        self.init_checkpoint = str(init_checkpoint or (state or {}).get("init_checkpoint", ""))
        env_cfg = env_config_of(cfg)
        seed_offset = self._init_process(env_device(env_cfg), cfg.threads, cfg.seed)
        library = make_library(env_cfg, cfg.clips, cfg.clip_weights)
        self.env = make_env(env_cfg, library, cfg.num_envs, seed=env_cfg.seed + seed_offset)
        # per clip id: 1 where the KL anchor applies, 0 on cfg.unanchored_clips
        self.anchored = torch.tensor(
            [float(c not in cfg.unanchored_clips) for c in cfg.clips], device=self.env.device
        )
        # cfg.replay_tolerance: the initial policy's success on the replay (measured at the start)
        self.replay_reference: float | None = None
        self.obs_layout = self.env.obs_layout
        obs_dim, act_dim = self.env.obs_dim, self.env.act_dim
        # built on the CPU (the same initial weights for a given seed on any device), then moved
        self.device = self.env.device
        self.actor = build_actor(cfg.policy, obs_dim, act_dim).to(self.device)
        self.critic = build_critic(cfg.policy, obs_dim).to(self.device)
        self.ppo = PPO(self.actor, self.critic, cfg.ppo)
        if init_checkpoint is not None:
            self._init_from(init_checkpoint)
            if self.ppo.anchor is not None:
                self.ppo.set_anchor(self.actor)  # the policy it starts from
        if state is not None:
            self._resume(state)
        self.actor.normalizer.frozen = cfg.freeze_actor_normalizer
        distributed.broadcast_module(self.actor)  # identical start on every rank
        distributed.broadcast_module(self.critic)
        self._open_run_folder(resumed=state is not None)

    @property
    def schedule(self) -> Schedule:
        c = self.cfg
        return Schedule(
            max_iterations=c.max_iterations,
            eval_every=c.eval_every,
            save_every=c.save_every,
            max_samples=c.max_samples,
            max_minutes=c.max_minutes,
            stop_on_success=c.stop_on_success,
            target_gt_err=c.target_gt_err,
            target_robust_success=c.target_robust_success,
        )

    @property
    def samples_per_rank_iteration(self) -> int:
        return self.cfg.ppo.horizon * self.cfg.num_envs

    @property
    def progress_label(self) -> str:
        return f"{self.kind} {','.join(self.cfg.clips)[:40]}"

    # ---------------------------------------------------------------- checkpoints
    def _init_from(self, path) -> None:
        """Start from another policy's actor (stage 3 from a distilled student)."""
        init = load_policy(path)
        check_obs_layout(init.obs_layout, self.obs_layout, init.path, "this environment")
        refuse_other_actions(init.trained_env_config, self.env.config, init.path)
        self.actor.load_state_dict(init.actor.state_dict())
        if "critic" in init.data:
            self.critic.load_state_dict(init.data["critic"])
        else:  # no critic in a student: warm-start its normaliser from the actor's
            self.critic.normalizer.load_state_dict(self.actor.normalizer.state_dict())

    def restore(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.ppo.load_state_dict(state["ppo"])
        self.replay_reference = state.get("replay_reference")

    def payload(self) -> dict:
        return {
            "kind": self.kind,
            "config": config_to_dict(self.cfg),
            "clips": list(self.cfg.clips),
            "obs_layout": self.obs_layout,
            "sim": self.env.sim_info,
            **({"init_checkpoint": self.init_checkpoint} if self.init_checkpoint else {}),
            "actor": to_cpu(self.actor.state_dict()),
            "critic": to_cpu(self.critic.state_dict()),
            "ppo": to_cpu(self.ppo.state_dict()),
            **(
                {} if self.replay_reference is None else {"replay_reference": self.replay_reference}
            ),
        }

    # ---------------------------------------------------------------- loop
    def collect(self, buf: RolloutBuffer, obs: torch.Tensor):
        env, actor, ppo = self.env, self.actor, self.ppo
        ep_stats = {"reward": 0.0, "terminated": 0.0, "truncated": 0.0}
        term_sums: dict[str, float] = {}
        with torch.inference_mode():
            values = ppo.value(obs)
            for _ in range(buf.rewards.shape[0]):
                update_normalizers((actor.normalizer, self.critic.normalizer), obs)
                mean, std = actor.act(obs)
                actions = mean + std * torch.randn_like(mean)
                logp = gaussian_log_prob(mean, std, actions)
                # the anchor's weight on obs's clips, read before step's resets change them
                anchor_weight = None if ppo.anchor is None else self.anchored[env.clip_ids]
                next_obs, reward, terminated, truncated, info = env.step(actions)
                next_values = ppo.value(next_obs)
                done = terminated | truncated
                boot_values = next_values.clone()
                if done.any() and "final_obs" in info:
                    boot_values[done] = ppo.value(info["final_obs"][done])
                buf.add(
                    obs, actions, logp, reward, values, boot_values, terminated, done,
                    anchor_weight,
                )  # fmt: skip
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
        return evaluate_actor(
            self.actor, env_config_of(self.cfg), self.cfg.clips, trials=self.cfg.eval_trials
        )

    def group_success(self, ev: dict) -> tuple[float, float]:
        """Mean success (robust where the evaluation ran trials) on cfg.unanchored_clips (the
        new clips) and on the others (the replay)."""
        new = set(self.cfg.unanchored_clips)

        def mean(names: list[str]) -> float:
            cells = [ev["clips"][n] for n in names]
            return sum(float(c.get("robust_success", c["success"])) for c in cells) / len(cells)

        clips = list(dict.fromkeys(self.cfg.clips))
        return mean([c for c in clips if c in new]), mean([c for c in clips if c not in new])

    def selection_key(self, ev: dict) -> tuple | None:
        # cfg.replay_tolerance: the new clips' success decides among the checkpoints that kept
        # the replay; while none has, the one that kept most of it leads
        if self.cfg.replay_tolerance is None:
            return None
        new, replay = self.group_success(ev)
        kept = replay >= self.replay_reference - self.cfg.replay_tolerance - 1e-9
        return (kept, new if kept else replay, replay, ev["success"], -ev["gt_err"])

    def is_best_candidate(self) -> bool:
        # before the first actor update the actor is still the initial policy: not a candidate
        return self.ppo.num_updates > self.cfg.ppo.critic_warmup_iterations

    def iterate(self, obs: torch.Tensor) -> tuple[torch.Tensor, dict]:
        it_start = time.perf_counter()
        self.buffer.step = 0
        obs, roll = self.collect(self.buffer, obs)
        t_collect = time.perf_counter() - it_start
        stats = self.ppo.update(self.buffer)
        t_iter = time.perf_counter() - it_start
        return obs, {
            "collect_frac": round(t_collect / t_iter, 3),
            **{k: round(v, 6) for k, v in roll.items()},
            **{k: round(v, 6) for k, v in stats.items()},
        }

    def train(self) -> dict:
        cfg = self.cfg
        self.buffer = RolloutBuffer(
            cfg.ppo.horizon, cfg.num_envs, self.env.obs_dim, self.env.act_dim, device=self.device
        )
        if cfg.replay_tolerance is not None and self.replay_reference is None and self.main:
            self.replay_reference = self.group_success(self.evaluate())[1]
        return super().train()

    def eval_columns(self, ev: dict | None) -> dict:
        if self.cfg.replay_tolerance is None:
            return {}
        if ev is None:
            return {"eval_new_success": "", "eval_replay_success": ""}
        new, replay = self.group_success(ev)
        return {"eval_new_success": round(new, 6), "eval_replay_success": round(replay, 6)}

    def summary_extras(self) -> dict:
        extras = {"update_precision": "bf16" if self.ppo.bf16 else "fp32"}  # ppo.bf16=none decides
        if self.replay_reference is not None:
            extras["replay_reference"] = self.replay_reference
        return extras
