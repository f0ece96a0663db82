"""Training configs: dataclasses with one place for defaults, named presets, CLI overrides.

Presets are plain data (nested dicts) applied on top of the dataclass defaults; ``--set a.b=v``
overrides any field. The resolved config is stored in every checkpoint and run folder.
"""

from __future__ import annotations

import ast
from dataclasses import asdict, dataclass, field, fields, is_dataclass

from polymimic.errors import UserError
from polymimic.learn.ppo import PPOConfig
from polymimic.policy.networks import PolicyConfig


@dataclass
class TrainConfig:
    clips: tuple[str, ...] = ("walk",)
    num_envs: int = 4096
    max_iterations: int = 5000
    max_samples: int = 0  # stop after this many env samples (0: no limit)
    max_minutes: float = 0.0  # stop after this wall time (0: no limit)
    eval_every: int = 50  # iterations
    save_every: int = 25  # iterations
    stop_on_success: bool = False  # stop once eval success == 1 and gt_err <= target_gt_err
    target_gt_err: float = 0.06
    seed: int = 0
    threads: int = 0  # torch threads (0: leave torch's default)
    # keep the actor's observation statistics fixed: a fine-tuned (distilled) network was fitted
    # to them, and re-estimating them on its own rollouts shifts every input it sees
    freeze_actor_normalizer: bool = False
    env: dict = field(default_factory=dict)  # TrackingEnvConfig overrides
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)


# Named presets. "paper": the paper's scale and the anchors' (PM2) hyperparameters.
# "cpu": what learned fastest per wall-clock second on the 2-core machine (see the issue notes).
# "tiny": for tests.
PRESETS: dict[str, dict] = {
    "paper": {
        "num_envs": 4096,
        "max_iterations": 5000,
        "env": {"action_mode": "absolute", "num_future": 2},
        "policy": {"actor_hidden": (1024, 512), "critic_hidden": (1024, 512)},
        "ppo": {
            "horizon": 32,
            "epochs": 1,
            "minibatches": 8,
            "actor_lr": 2e-5,
            "critic_lr": 1e-4,
            "max_grad_norm": 50.0,
            "bounds_coef": 10.0,
        },
    },
    "cpu": {
        "num_envs": 512,
        "max_iterations": 100000,
        "max_samples": 10_000_000,
        "max_minutes": 60.0,
        "eval_every": 20,
        "save_every": 10,
        "stop_on_success": True,
        "env": {"action_mode": "residual", "num_future": 2},
        "policy": {"actor_hidden": (512, 256), "critic_hidden": (512, 256), "action_std": 0.1},
        "ppo": {
            "horizon": 16,
            "epochs": 3,
            "minibatches": 4,
            "actor_lr": 1e-4,
            "critic_lr": 3e-4,
            "max_grad_norm": 1.0,
            "gamma": 0.95,
        },
    },
    "tiny": {
        "num_envs": 8,
        "max_iterations": 2,
        "eval_every": 1,
        "save_every": 1,
        "env": {"num_future": 1},
        "policy": {"actor_hidden": (32,), "critic_hidden": (32,)},
        "ppo": {"horizon": 4, "epochs": 1, "minibatches": 2},
    },
}


def _merge(obj, overrides: dict, where: str):
    for key, value in overrides.items():
        if is_dataclass(obj):
            names = {f.name for f in fields(obj)}
            if key not in names:
                raise UserError(f"{where}: unknown config field '{key}' (known: {sorted(names)})")
            cur = getattr(obj, key)
            if is_dataclass(cur) and isinstance(value, dict):
                _merge(cur, value, f"{where}.{key}")
            elif isinstance(cur, dict) and isinstance(value, dict):
                setattr(obj, key, {**cur, **value})
            else:
                if isinstance(cur, tuple) and isinstance(value, list | tuple):
                    value = tuple(value)
                setattr(obj, key, value)
        else:
            raise UserError(f"{where}: cannot set '{key}'")
    return obj


def parse_override(text: str) -> dict:
    """'ppo.actor_lr=3e-4' -> {'ppo': {'actor_lr': 0.0003}}; values are Python literals."""
    if "=" not in text:
        raise UserError(f"--set expects key=value, got '{text}'")
    key, raw = text.split("=", 1)
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw  # a bare string
    out: dict = {}
    cur = out
    parts = key.strip().split(".")
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = value
    return out


def make_config(preset: str = "cpu", overrides: list[str] | None = None, **fields_) -> TrainConfig:
    if preset not in PRESETS:
        raise UserError(f"unknown preset '{preset}' (choose from {', '.join(PRESETS)})")
    cfg = _merge(TrainConfig(), PRESETS[preset], f"preset {preset}")
    cfg = _merge(cfg, fields_, "config")
    for text in overrides or []:
        cfg = _merge(cfg, parse_override(text), f"--set {text}")
    return cfg


def config_to_dict(cfg) -> dict:
    return asdict(cfg)


def config_from_dict(d: dict) -> TrainConfig:
    return _merge(TrainConfig(), d, "checkpoint config")
