"""One loader (checkpoint -> policy + env settings), one evaluation core, the humanoid signature."""

import dataclasses
import hashlib
import json
import re

import mujoco
import numpy as np
import pytest
import torch

from polymimic import humanoid
from polymimic.env.factory import make_env
from polymimic.env.observations import obs_layout
from polymimic.errors import UserError
from polymimic.eval.core import StepFrame, clip_steps, eval_steps, run_trials, summarize
from polymimic.eval.evaluate import evaluate_checkpoint, evaluate_policy
from polymimic.learn.config import config_to_dict, make_config
from polymimic.policy import checkpoint as ckpt
from polymimic.policy.loader import (
    build_actor,
    env_config_of,
    load_policy,
    policy_config_of,
)
from polymimic.viz.rollout import rollout_policy

CLIP = "skip_to_stand"  # the shortest paper clip: 129 frames, 128 control steps


def _save(path, env=None, seed=0):
    """A checkpoint of an untrained tiny actor (what the loader reads; no training needed)."""
    cfg = make_config(
        "tiny", clips=(CLIP,), seed=seed, env={"action_mode": "residual", **(env or {})}
    )
    env_cfg = env_config_of(cfg)
    torch.manual_seed(0)
    actor = build_actor(cfg.policy, int(obs_layout(env_cfg.num_future)["obs_dim"]), 69)
    payload = {
        "kind": "expert",
        "config": config_to_dict(cfg),
        "clips": [CLIP],
        "obs_layout": obs_layout(env_cfg.num_future),
        "actor": actor.state_dict(),
    }
    return ckpt.save_checkpoint(path, payload)


@pytest.fixture(scope="module")
def path(tmp_path_factory):
    return _save(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


# ------------------------------------------------------------------ the loader


def test_load_policy_gives_actor_and_trained_env_settings(path):
    policy = load_policy(path)
    assert policy.clips == [CLIP] and policy.kind == "expert" and policy.path == str(path)
    assert not policy.actor.training
    assert policy.policy_config.actor_hidden == (32,)  # the checkpoint's lists as tuples
    cfg = policy.trained_env_config
    assert cfg.num_future == 1 and cfg.action_mode == "residual" and cfg.backend == "cpu"
    assert policy.obs_layout == obs_layout(1)
    assert load_policy(policy) is policy
    env = policy.make_env()
    assert env.eval_mode and env.num_envs == 1 and env.library.clip_names == [CLIP]
    assert env.obs_layout == policy.obs_layout


def test_a_checkpoint_keeps_the_physics_it_was_trained_at(tmp_path):
    """Checkpoints from before the 1/60 s default store only the sim fields that differed from
    the defaults of their day: the missing ones come from their recorded ``sim`` block, then
    from the old defaults (1/120 s x 4, armature 0.02), never from today's."""
    path = _save(tmp_path / "old.pt")
    data = torch.load(path, weights_only=False)
    data["config"] = (
        json.loads(data["config"]) if isinstance(data["config"], str) else data["config"]
    )
    data["config"]["env"]["sim"] = {"nthread": 1}  # the committed checkpoints' partial form
    data.pop("checksum", None)
    ckpt.save_checkpoint(path, {k: v for k, v in data.items() if k not in ("format", "humanoid")})
    sim = load_policy(path).trained_env_config.sim
    assert (sim.timestep, sim.substeps, sim.armature) == (1 / 120, 4, 0.02) and sim.nthread == 1
    recorded = {"timestep": 1 / 90, "substeps": 3, "backend": "mujoco.batch.Batch (cpu)"}
    sim = env_config_of(data["config"], recorded).sim
    assert (sim.timestep, sim.substeps, sim.armature) == (1 / 90, 3, 0.02)
    # a full config (every checkpoint written since) is taken as it is
    sim = env_config_of(make_config("tiny"), recorded).sim
    assert (sim.timestep, sim.substeps, sim.armature) == (1 / 60, 2, 0.15)


def test_env_config_of_one_seed_rule():
    cfg = make_config("tiny", seed=7)
    assert env_config_of(cfg).seed == 7  # the run's seed, the only one a run has
    with pytest.raises(UserError, match="set seed=3 instead"):
        make_config("tiny", ["env.seed=3"])
    as_stored = config_to_dict(cfg)  # a checkpoint's config: the same settings
    assert env_config_of(as_stored) == env_config_of(cfg)
    assert policy_config_of(as_stored) == cfg.policy


def test_backend_rule_of_eval_and_the_one_env_tools(tmp_path):
    """Trained on warp/cuda:7: as trained by default, another backend drops the device."""
    gpu = _save(tmp_path / "gpu.pt", env={"backend": "warp", "device": "cuda:7"})
    trained = load_policy(gpu).env_config()
    assert (trained.backend, trained.device) == ("warp", "cuda:7")
    on_cpu = load_policy(gpu, backend="cpu").env_config()
    assert (on_cpu.backend, on_cpu.device) == ("cpu", None)
    same = load_policy(gpu, backend="warp").env_config()
    assert (same.backend, same.device) == ("warp", "cuda:7")
    other = load_policy(gpu, backend="warp", device="cpu").env_config()
    assert (other.backend, other.device) == ("warp", "cpu")
    assert on_cpu.num_future == trained.num_future == 1
    with pytest.raises(UserError, match="backend"):
        load_policy(gpu, backend="gpu")


def test_a_bad_layout_is_refused_in_one_line(tmp_path, path):
    data = torch.load(path, weights_only=True)
    del data["checksum"]  # edited by hand: no checksum to verify
    data["config"] = data["config"].replace('"num_future": 1', '"num_future": 2')
    torch.save(data, tmp_path / "k2.pt")
    with pytest.raises(UserError, match="incompatible observation layouts") as e:
        load_policy(tmp_path / "k2.pt")
    assert "\n" not in str(e.value) and "num_future=1" in str(e.value)


# ------------------------------------------------------------------ the evaluation core


def test_step_count_rule():
    # 229 frames at 30 fps in float32: 228.99999 steps; the rule says 228, plain floor 227
    d32 = torch.tensor(228 / 30, dtype=torch.float32)
    assert int(torch.floor(d32.double() * 30)) == 227
    assert int(eval_steps(d32, 1 / 30)) == 228
    assert int(eval_steps(0.2, 1 / 30)) == 6
    assert eval_steps(torch.tensor([1.0, 0.5]), 0.25).tolist() == [4, 2]


def test_batched_trials_equal_single_trials(path):
    """Two envs per clip (the next issue's perturbed trials) give each clip's single result."""
    policy = load_policy(path)
    clips = [CLIP, "crouch"]
    steps = torch.full((2,), 20)
    single = run_trials(policy.actor, policy.make_env(clips), steps)
    env = policy.make_env(clips, num_envs=4, eval_clip_ids=torch.tensor([1, 0, 0, 1]))
    batched = run_trials(policy.actor, env, torch.full((4,), 20))
    assert batched.clip_ids.tolist() == [1, 0, 0, 1]
    # equal to float32 rounding: on some CPUs (AVX2 MKL) a GEMM's bits depend on its row count,
    # and 20 closed-loop steps carry them on (measured: 1.1e-9 m)
    torch.testing.assert_close(batched.gt_err, single.gt_err[[1, 0, 0, 1]], rtol=0, atol=1e-6)
    b, s = summarize(batched, clips), summarize(single, clips)
    assert b["success"] == s["success"] and b["gt_err"] == pytest.approx(s["gt_err"], abs=1e-6)
    for clip in clips:
        assert b["clips"][clip]["success"] == s["clips"][clip]["success"]
        assert b["clips"][clip]["steps"] == s["clips"][clip]["steps"]
        for key in ("gt_err", "gt_err_max"):
            assert b["clips"][clip][key] == pytest.approx(s["clips"][clip][key], abs=1e-6)
    one = summarize(single, clips)["clips"][CLIP]
    assert one["steps"] == 20 and one["gt_err"] == pytest.approx(float(single.gt_err[0]))
    with pytest.raises(ValueError, match="crouch"):
        summarize(dataclasses.replace(single, clip_ids=torch.tensor([0, 0])), clips)


def test_rollout_and_eval_are_one_core(path):
    """render/view's rollout of a clip summarises exactly as `polymimic eval` of that clip."""
    ev = evaluate_checkpoint(path)
    r = rollout_policy(path, CLIP)
    c = ev["clips"][CLIP]
    assert c["steps"] == r["steps"] == 128 and len(r["times"]) == 128
    assert r["gt_err_mean"] == pytest.approx(c["gt_err"], abs=1e-9)
    assert r["gt_err_max"] == c["gt_err_max"] and r["success"] == c["success"]
    assert evaluate_policy(load_policy(path)) == {
        k: v for k, v in ev.items() if k not in ("checkpoint", "kind", "iteration", "samples")
    }


def test_recorder_sees_offset_free_states_and_the_reference(path):
    policy = load_policy(path)
    spread = dataclasses.replace(policy.env_config(), spawn_spacing=3.0)  # offsets != 0
    env = make_env(spread, [CLIP, "crouch"], num_envs=2, eval_mode=True)
    frames: list[StepFrame] = []
    run_trials(policy.actor, env, torch.tensor([5, 5]), recorder=frames.append)
    assert env.spawn_offset[:, :2].abs().max() > 1.0
    assert [f.step for f in frames] == list(range(6))
    first = frames[0]
    assert first.sim_qpos.shape == first.ref_qpos.shape == (2, humanoid.NQ)
    assert torch.all(first.in_episode) and torch.all(first.gt_err < 1e-5)
    torch.testing.assert_close(first.sim_qpos, first.ref_qpos, rtol=0, atol=1e-5)
    for f in frames:  # offsets removed: the body stays near its reference
        assert (f.sim_qpos[:, :3] - f.ref_qpos[:, :3]).norm(dim=-1).max() < 0.5
        np.testing.assert_allclose(f.times.numpy(), f.step / 30.0, atol=1e-9)
    assert int(clip_steps(env)[1]) == 152  # crouch: 153 frames


# ------------------------------------------------------------------ the humanoid signature


def _compile(text: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(text)


def _heavier(text: str) -> str:
    """The MJCF with the pelvis 10% denser (a real change of the body)."""
    return re.sub(
        r'density="([0-9.]+)"', lambda m: f'density="{float(m.group(1)) * 1.1:g}"', text, count=1
    )


def test_signature_is_the_compiled_body_not_its_text():
    text = humanoid.build_mjcf()
    spaced = re.sub(r" ", "  ", text).replace("\n", "\n\n    ")  # whitespace only
    assert hashlib.sha256(spaced.encode()).hexdigest() != hashlib.sha256(text.encode()).hexdigest()
    base = ckpt.model_signature(_compile(text))
    assert base == ckpt.humanoid_signature()
    assert ckpt.model_signature(_compile(spaced)) == base
    assert ckpt.model_signature(humanoid.load_model(timestep=1 / 240)) == base
    heavy = _compile(_heavier(text))
    assert heavy.body_mass[1] > _compile(text).body_mass[1]
    assert ckpt.model_signature(heavy) != base


def test_checkpoints_of_another_body_are_refused(tmp_path, path, monkeypatch):
    raw = torch.load(path, weights_only=True)
    del raw["checksum"]  # edited by hand: no checksum to verify
    assert raw["humanoid"] == ckpt.humanoid_signature()
    legacy = dict(raw, humanoid="0f5cbad72e026009")  # the committed checkpoints' text hash
    torch.save(legacy, tmp_path / "legacy.pt")
    assert ckpt.load_checkpoint(tmp_path / "legacy.pt")["kind"] == "expert"
    torch.save(dict(raw, humanoid="0123456789abcdef"), tmp_path / "unknown.pt")
    with pytest.raises(UserError, match="different humanoid"):
        ckpt.load_checkpoint(tmp_path / "unknown.pt")

    heavier = ckpt.model_signature(_compile(_heavier(humanoid.build_mjcf())))
    monkeypatch.setattr(ckpt, "humanoid_signature", lambda: heavier)
    for p in (path, tmp_path / "legacy.pt"):  # a legacy hash counts only for its own body
        with pytest.raises(UserError, match="different humanoid") as e:
            load_policy(p)
        assert "\n" not in str(e.value) and str(p) in str(e.value)
