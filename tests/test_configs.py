"""Typed configs: nested overrides merge, values are converted to their field's type or refused."""

import json

import pytest

from polymimic.cli import main
from polymimic.configs import apply_overrides, describe, from_dict, to_dict
from polymimic.env.tracking import TrackingEnvConfig
from polymimic.errors import UserError
from polymimic.learn.config import (
    DistillConfig,
    TrainConfig,
    config_from_dict,
    make_config,
    make_distill_config,
)
from polymimic.learn.pipeline import PIPELINE_PRESETS


def test_two_overrides_of_one_nested_section_both_survive():
    cfg = make_config("cpu", ["env.reward.w_gp=0.6", "env.reward.c_gp=-50"])
    assert cfg.env.reward.w_gp == 0.6 and cfg.env.reward.c_gp == -50.0
    # and the preset's other values of the same sections are kept
    assert cfg.env.action_mode == "residual" and cfg.env.reward.w_gr == 0.3
    cfg = make_config("cpu", ["ppo.actor_lr=3e-4", "ppo.epochs=5", "env.sim.nthread=1"])
    assert (cfg.ppo.actor_lr, cfg.ppo.epochs, cfg.ppo.horizon) == (3e-4, 5, 16)
    assert cfg.env.sim.nthread == 1 and cfg.env.sim.substeps == 2


def test_values_are_read_as_their_fields_type():
    cfg = make_config(
        "cpu",
        [
            "clips=walk",
            "policy.actor_hidden=256,128",
            "stop_on_success=false",
            "ppo.desired_kl=0.01",
            "env.sim.torque_limit=500",
            "max_samples=2e6",
        ],
    )
    assert cfg.clips == ("walk",)  # one clip, not four one-letter clips
    assert cfg.policy.actor_hidden == (256, 128)
    assert cfg.stop_on_success is False
    assert cfg.ppo.desired_kl == 0.01 and cfg.env.sim.torque_limit == 500.0
    assert cfg.max_samples == 2_000_000 and isinstance(cfg.max_samples, int)
    cfg = apply_overrides(cfg, ["clips=walk,crawl", "ppo.desired_kl=none", "clips=['a', 'b']"])
    assert cfg.clips == ("a", "b") and cfg.ppo.desired_kl is None


@pytest.mark.parametrize(
    "override, message",
    [
        ("ppo=3", r"ppo is a section \(PPOConfig\)"),
        ("ppo.actor_lr=fast", r"TrainConfig.ppo.actor_lr: expected float, got 'fast'"),
        ("ppo.actor_lr=-1", r"TrainConfig.ppo.actor_lr: -1.0 is out of range \(float > 0\)"),
        ("num_envs=1e308", r"num_envs: 1000.*\.\.\. is out of range \(int in \[1, 1048576\]\)"),
        ("ppo.gamma=2", r"out of range \(float in \[0, 1\]\)"),
        ("ppo.actor_rl=1e-4", r"unknown field 'actor_rl' of PPOConfig"),
        ("env.action_mode=torque", r"not allowed \(str, one of 'absolute', 'residual'\)"),
        ("num_envs=1.5", r"num_envs: expected int, got 1.5"),
        ("num_envs=true", r"num_envs: expected int"),
        ("stop_on_success=maybe", r"expected bool, got 'maybe'"),
        ("policy.actor_hidden=512,x", r"actor_hidden\[1\]: expected int"),
        ("policy.actor_hidden=0", r"out of range"),
        ("env.sim.timestep=0.1", r"env.sim.timestep: 0.1 is out of range \(float in \(0, 0.05\]\)"),
        ("env.seed=3", r"set seed=3 instead"),
        ("clips=", r"at least one clip"),
        ("clip_weights=1,2", r"clip_weights: one weight >= 0 per clip \(1, not all 0\), got 2"),
        ("clip_weights=0", r"clip_weights: one weight >= 0 per clip"),
        ("unanchored_clips=crawl", r"unanchored_clips: not among the run's clips: crawl"),
        ("replay_tolerance=0.02", r"replay_tolerance: needs unanchored_clips"),
        ("replay_tolerance=-1", r"replay_tolerance: -1.0 is out of range"),
        ("target_gt_err=nan", r"expected a number, got nan"),
        ("no_equals_sign", r"FIELD=VALUE"),
    ],
)
def test_bad_overrides_are_refused_in_one_line(override, message):
    with pytest.raises(UserError, match=message) as e:
        make_config("cpu", [override])
    assert "\n" not in str(e.value)
    assert str(e.value).startswith(f"--set {override}")


def test_wrong_types_in_code_and_checkpoints_are_refused():
    with pytest.raises(UserError, match="TrainConfig.num_envs: expected int"):
        TrainConfig(num_envs="many")
    with pytest.raises(UserError, match="unknown field 'actor_lr' of TrainConfig"):
        config_from_dict({"actor_lr": 1e-3})
    with pytest.raises(UserError, match="dagger_ratio"):
        make_distill_config("smoke", dagger_ratio=1.5)


def test_resolved_configs_round_trip_through_json():
    for cfg in (
        make_config("cpu", ["env.reward.w_gp=0.6", "ppo.desired_kl=0.02"]),
        make_distill_config("cpu", experts={"walk": "walk.pt"}, dagger_ratio=0.25),
        PIPELINE_PRESETS["cpu"],
    ):
        text = json.dumps(to_dict(cfg))
        assert from_dict(type(cfg), json.loads(text)) == cfg


def test_older_checkpoints_partial_env_sections_resolve_over_the_defaults():
    # the form of the committed checkpoints' configs: env held only the changed fields
    old = {"clips": ["walk"], "env": {"action_mode": "residual", "sim": {"nthread": 1}}}
    cfg = config_from_dict(old)
    assert cfg.env == TrackingEnvConfig(action_mode="residual", sim={"nthread": 1})
    assert cfg.clips == ("walk",)


def test_presets_are_values_of_the_config_classes():
    cpu = make_config("cpu")
    assert isinstance(cpu, TrainConfig) and cpu.num_envs == 512 and cpu.ppo.horizon == 16
    assert isinstance(make_distill_config("cpu"), DistillConfig)
    pp = PIPELINE_PRESETS["cpu"]
    # the fine-tunes and the baseline train the students' network in the students' env
    assert pp.finetune.policy == pp.distill.policy == pp.scratch.policy
    assert pp.finetune.env == pp.distill.env and pp.finetune.freeze_actor_normalizer
    assert pp.finetune.ppo.critic_warmup_iterations == 50 and pp.scratch.max_samples == 11_000_000
    with pytest.raises(UserError, match="unknown training preset 'fast'"):
        make_config("fast")


def test_describe_lists_every_leaf_field_with_type_and_range():
    rows = {r["field"]: r for r in describe(make_config("cpu"))}
    assert rows["ppo.actor_lr"]["type"] == "float" and rows["ppo.actor_lr"]["range"] == "> 0"
    assert rows["env.start_prob"]["range"] == "in [0, 1]"
    assert rows["env.sim.timestep"]["value"] == pytest.approx(1 / 60)
    assert rows["policy.actor_hidden"]["value"] == (512, 256)
    assert "env.reward.w_gp" in rows and "env" not in rows


def test_cli_refuses_a_bad_override_before_any_work(tmp_path, capsys):
    run = tmp_path / "run"
    code = main(["train", "expert", "--clip", "walk", "--run", str(run), "--set", "ppo.lr=1"])
    assert code == 2 and not run.exists()
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown field 'lr' of PPOConfig" in err
    code = main(["pipeline", "--preset", "smoke", "--out", str(tmp_path / "o"), "--set", "x=1"])
    assert code == 2 and not (tmp_path / "o").exists()


def test_cli_config_prints_the_resolved_preset(capsys):
    assert main(["config", "train", "--preset", "cpu", "--set", "ppo.epochs=7", "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["ppo"]["epochs"] == 7 and shown["env"]["action_mode"] == "residual"
    assert main(["config", "distill", "--preset", "smoke"]) == 0
    assert "dagger_ratio" in capsys.readouterr().out


def test_clip_weights_set_each_clips_share_of_the_training_episodes():
    from polymimic.env.factory import make_library

    cfg = make_config("cpu", ["clips=walk,crawl", "clip_weights=3,1"])
    library = make_library(cfg.env, cfg.clips, cfg.clip_weights)
    assert library.weights.tolist() == [0.75, 0.25]
    assert make_library(cfg.env, cfg.clips, ()).weights.tolist() == [0.5, 0.5]  # empty: equal
