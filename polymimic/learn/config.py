"""What a run records: the training, distillation and pipeline configs, and their presets.

Every config is a typed dataclass (:mod:`polymimic.configs`): nested sections (``env``,
``env.sim``, ``env.reward``, ``policy``, ``ppo``) merge field by field, and every value is
converted to its field's type and checked against its range, or refused with one line.
Presets are values of the same dataclasses; ``--set FIELD=VALUE`` overrides any field. The
resolved config is stored in every checkpoint and run folder (``config.json``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from polymimic.configs import Config, apply_overrides, from_dict, merge, param, to_dict
from polymimic.dataset import expand_clips
from polymimic.env.tracking import TrackingEnvConfig
from polymimic.errors import UserError
from polymimic.learn.ppo import PPOConfig
from polymimic.policy.networks import PolicyConfig


@dataclass
class RunConfig(Config):
    """What every training run has: its clips, environment, network, budgets and cadence."""

    clips: tuple[str, ...] = param(("walk",), "clip names of the dataset spec")
    clip_weights: tuple[float, ...] = param(
        (), "each clip's share of the training episodes, in the order of clips (empty: equal)"
    )
    num_envs: int = param(512, "parallel environments", ge=1, le=1 << 20)
    max_iterations: int = param(1000, "stop after this many iterations", ge=1)
    max_minutes: float = param(0.0, "stop after this wall time (0: no limit)", ge=0)
    eval_every: int = param(25, "iterations between evaluations", ge=1)
    eval_trials: int = param(
        0, "perturbed trials per clip at each evaluation (0: the nominal rollout only)", ge=0
    )
    save_every: int = param(25, "iterations between checkpoints", ge=1)
    seed: int = param(0, "seed of the weights, the actions and the environment's resets", ge=0)
    threads: int = param(0, "torch threads (0: leave torch's default)", ge=0)
    env: TrackingEnvConfig = param(factory=TrackingEnvConfig)
    policy: PolicyConfig = param(factory=PolicyConfig)

    def check(self) -> None:
        self.clips = expand_clips(self.clips)  # a group of the dataset spec -> its clips
        if not self.clips:
            raise UserError(f"{type(self).__name__}.clips: at least one clip is needed")
        w = self.clip_weights
        if w and (len(w) != len(self.clips) or not all(x >= 0 for x in w) or not sum(w) > 0):
            raise UserError(
                f"{type(self).__name__}.clip_weights: one weight >= 0 per clip ({len(self.clips)}"
                f", not all 0), got {len(w)}: {w}"
            )
        if self.env.seed != 0:  # one seed per run: the environment's is derived from it
            raise UserError(
                f"{type(self).__name__}.env.seed: a run's environment is seeded by its 'seed' "
                f"field; set seed={self.env.seed} instead"
            )


@dataclass
class TrainConfig(RunConfig):
    """A PPO run: a stage-1 expert, a stage-3 fine-tune or the from-scratch baseline."""

    num_envs: int = param(4096, "parallel environments", ge=1, le=1 << 20)
    max_iterations: int = param(5000, "stop after this many iterations", ge=1)
    eval_every: int = param(50, "iterations between evaluations", ge=1)
    max_samples: int = param(0, "stop after this many env samples (0: no limit)", ge=0)
    stop_on_success: bool = param(False, "stop once success == 1 and gt_err <= target_gt_err")
    target_gt_err: float = param(0.06, "m, the gt_err that stop_on_success asks for", gt=0)
    target_robust_success: float = param(
        1.0, "the robust success that stop_on_success asks for (with eval_trials)", ge=0, le=1
    )
    # a fine-tuned (distilled) network was fitted to its observation statistics; re-estimating
    # them on its own rollouts shifts every input it sees
    freeze_actor_normalizer: bool = param(False, "keep the actor's observation statistics")
    # --adapt: the KL anchor keeps what the policy did on the clips it knew (the replay), and
    # leaves the states of the new clips to the advantages
    unanchored_clips: tuple[str, ...] = param(
        (), "clips (of clips) on whose states ppo.anchor_kl_coef's KL penalty is not applied"
    )
    # --adapt: a checkpoint that learnt the new clips by forgetting the others is no adaptation
    replay_tolerance: float | None = param(
        None,
        "with unanchored_clips: the best checkpoint is the one with the highest success on "
        "them among those whose success on the other clips (robust, with eval_trials) is at "
        "most this below the initial policy's (None: every clip ranks alike)",
        ge=0,
        le=1,
    )
    ppo: PPOConfig = param(factory=PPOConfig)

    def check(self) -> None:
        super().check()
        if stray := [c for c in self.unanchored_clips if c not in self.clips]:
            raise UserError(
                f"TrainConfig.unanchored_clips: not among the run's clips: {', '.join(stray)}"
            )
        if self.replay_tolerance is not None and not 0 < len(self.unanchored_clips) < len(
            set(self.clips)
        ):
            raise UserError(
                "TrainConfig.replay_tolerance: needs unanchored_clips (the new clips) and at "
                "least one other clip (the replay)"
            )


@dataclass
class DistillConfig(RunConfig):
    """Stage 2: BC warm-up, then DAgger with a share ``dagger_ratio`` of student-driven envs."""

    experts: dict[str, str] = param(
        factory=dict,
        doc="clip -> expert checkpoint path ('mirror:PATH' for a mirrored clip: PATH's mirror)",
    )
    horizon: int = param(32, "control steps per env per iteration", ge=1, le=100_000)
    warmup_iterations: int = param(100, "pure BC iterations (all expert-driven)", ge=0)
    dagger_ratio: float = param(0.75, "share of student-driven envs after the warm-up", ge=0, le=1)
    student_samples_actions: bool = param(True, "student-driven envs sample from its Gaussian")
    # off-path states for the student to learn recoveries from: the labels stay the experts'
    # means, only the executed actions are disturbed
    action_noise: float = param(
        0.0, "std (action units) of Gaussian noise on every executed action", ge=0, le=2
    )
    dataset_size: int = param(1_000_000, "most recent labelled samples kept", ge=1, le=10**9)
    epochs: int = param(2, "passes over a slice of the dataset per iteration", ge=1, le=1000)
    batch_size: int = param(4096, "samples per gradient step", ge=1, le=10**8)
    updates_per_iteration: int = param(8, "gradient steps per iteration", ge=1, le=10_000)
    lr: float = param(3e-4, "Adam learning rate", gt=0)
    lr_final_frac: float = param(1.0, "linear decay to lr * this over the budget", gt=0, le=1)
    max_grad_norm: float = param(1.0, "gradient-norm clip", gt=0)
    # the student's fit is its iteration's largest cost (1.75 s of ~3.6 s for a 1024-512 student
    # on 2 cores); bf16 dot products cut it to 0.5 s where the CPU has them (ppo.bf16 likewise)
    bf16: bool | None = param(
        False, "bf16 autocast for the student's update; none: where the CPU computes bf16 natively"
    )

    def validate(self) -> None:
        """What a distillation needs beyond valid fields: an expert for every clip."""
        missing = [c for c in self.clips if c not in self.experts]
        if missing:
            raise UserError(f"no expert given for clip(s): {', '.join(missing)}")


# ---------------------------------------------------------------- presets

# "cpu": the environment and network that learned fastest per wall-clock second on the 2-core
# machine (residual actions, 512-256 MLPs); every stage and the baseline share them
_CPU_ENV = TrackingEnvConfig(action_mode="residual", num_future=2)
_CPU_POLICY = PolicyConfig(actor_hidden=(512, 256), critic_hidden=(512, 256), action_std=0.1)

TRAIN_PRESETS: dict[str, TrainConfig] = {
    # the paper's scale and the anchors' (ProtoMotions 2) hyperparameters: the defaults
    "paper": TrainConfig(),
    "cpu": TrainConfig(
        num_envs=512, max_iterations=100000, max_samples=10_000_000, max_minutes=60.0,
        eval_every=20, save_every=10, stop_on_success=True, env=_CPU_ENV, policy=_CPU_POLICY,
        ppo=PPOConfig(horizon=16, epochs=3, minibatches=4, actor_lr=1e-4, critic_lr=3e-4,
                      max_grad_norm=1.0, gamma=0.95, bounds_coef=0.0),
    ),
    # for tests
    "tiny": TrainConfig(
        num_envs=8, max_iterations=2, eval_every=1, save_every=1,
        env=TrackingEnvConfig(num_future=1),
        policy=PolicyConfig(actor_hidden=(32,), critic_hidden=(32,)),
        ppo=PPOConfig(horizon=4, epochs=1, minibatches=2, bounds_coef=0.0),
    ),
}  # fmt: skip

DISTILL_PRESETS: dict[str, DistillConfig] = {
    "cpu": DistillConfig(horizon=16, env=_CPU_ENV, policy=_CPU_POLICY),
    "paper": DistillConfig(
        num_envs=4096, horizon=32, warmup_iterations=1000, max_iterations=10000,
        eval_every=100, lr=2e-5,
    ),
    "smoke": DistillConfig(
        num_envs=8, horizon=4, warmup_iterations=1, max_iterations=2, eval_every=1,
        save_every=1, batch_size=32, updates_per_iteration=1, dataset_size=1024,
        env=TrackingEnvConfig(num_future=1),
        policy=PolicyConfig(actor_hidden=(32,), critic_hidden=(32,)),
    ),
}  # fmt: skip


def _preset(presets: dict, name: str, what: str):
    if name not in presets:
        raise UserError(f"unknown {what} preset '{name}' (choose from {', '.join(presets)})")
    return presets[name]


def make_config(preset: str = "cpu", overrides: list[str] | None = None, **fields_) -> TrainConfig:
    """A preset with ``fields_`` (Python values, nested dicts merge) and then ``overrides``
    (``FIELD=VALUE`` strings, as ``--set`` takes them) applied."""
    cfg = merge(_preset(TRAIN_PRESETS, preset, "training"), fields_)
    return apply_overrides(cfg, overrides)


def finetune_config(
    cfg: TrainConfig, student, overrides: list[str] | None = None, **fields_
) -> TrainConfig:
    """The config of a PPO fine-tune of ``student`` (a loaded
    :class:`~polymimic.policy.loader.Policy`) from ``cfg``: the student's network and env
    settings (re-seeded by the run's own seed) with its actor's observation statistics kept,
    then ``fields_`` and ``overrides`` (which still win, e.g. ``env.backend=warp``)."""
    env = dataclasses.replace(student.trained_env_config, seed=0)
    cfg = merge(cfg, {"policy": student.policy_config, "env": env, "freeze_actor_normalizer": True})
    return apply_overrides(merge(cfg, fields_), overrides)


def make_distill_config(
    preset: str = "cpu", overrides: list[str] | None = None, **fields_
) -> DistillConfig:
    cfg = merge(_preset(DISTILL_PRESETS, preset, "distillation"), fields_)
    return apply_overrides(cfg, overrides)


def config_to_dict(cfg) -> dict:
    return to_dict(cfg)


def config_from_dict(d: dict) -> TrainConfig:
    """A TrainConfig from its ``to_dict`` form (also the partial form of older checkpoints,
    whose ``env`` holds only the fields that differed from the defaults)."""
    return from_dict(TrainConfig, d, "checkpoint config")


def distill_config_from_dict(d: dict) -> DistillConfig:
    return from_dict(DistillConfig, d, "distillation config")
