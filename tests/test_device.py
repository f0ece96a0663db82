"""The env and the PPO learner keep every tensor on the simulator's device.

On the CPU: the warp backend's CPU device trains end to end, and the (unchanged) CPU path is
deterministic for a seed. The CUDA test runs only where a GPU is lent.
"""

import json

import pytest
import torch

from polymimic.errors import UserError
from polymimic.learn.config import make_config
from polymimic.learn.train import PPOTrainer
from polymimic.policy.checkpoint import load_checkpoint
from polymimic.sim.warp import cuda_available, warp_available

needs_warp = pytest.mark.skipif(not warp_available(), reason="mujoco_warp is not installed")


def _train(tmp_path, name: str, **fields) -> PPOTrainer:
    cfg = make_config("tiny", clips=("walk",), max_iterations=2, **fields)
    trainer = PPOTrainer(cfg, tmp_path / name, show_progress=False)
    summary = trainer.train()
    assert summary["iteration"] == 2
    return trainer


def _assert_on(trainer: PPOTrainer, device: torch.device) -> None:
    env = trainer.env
    assert env.device == device
    names = ("clip_ids", "times", "episode_step", "spawn_offset", "_durations", "_grid",
             "_next_ref_dof_pos", "_all", "eval_clip_ids", "obs")  # fmt: skip
    for name in names:
        assert getattr(env, name).device == device, name
    assert env.library.device == device
    assert env.generator.device == device
    for module in (trainer.actor, trainer.critic, trainer.ppo.value_norm):
        for t in [*module.parameters(), *module.buffers()]:
            assert t.device == device


def _assert_cpu_checkpoint(trainer: PPOTrainer) -> None:
    data = load_checkpoint(trainer.ckpt_dir / "last.pt")
    assert data["iteration"] == 2
    for key in ("actor", "critic"):
        assert all(v.device.type == "cpu" for v in data[key].values())


def test_cpu_backend_is_deterministic(tmp_path):
    """Same seed, same final weights: the device plumbing leaves the CPU path as it was."""
    a = _train(tmp_path, "a")
    b = _train(tmp_path, "b")
    _assert_on(a, torch.device("cpu"))
    sa, sb = a.actor.state_dict(), b.actor.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    for k, v in a.critic.state_dict().items():
        assert torch.equal(v, b.critic.state_dict()[k]), k
    _assert_cpu_checkpoint(a)


@needs_warp
def test_warp_backend_on_cpu_trains(tmp_path):
    t = _train(tmp_path, "warp_cpu", env={"backend": "warp", "device": "cpu"})
    _assert_on(t, torch.device("cpu"))
    _assert_cpu_checkpoint(t)
    assert t.env.sim_info["device"] == "cpu"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.skipif(not (warp_available() and cuda_available()), reason="warp sees no CUDA")
def test_warp_backend_on_cuda_trains(tmp_path):
    t = _train(tmp_path, "warp_cuda", env={"backend": "warp", "device": "cuda:0"})
    _assert_on(t, torch.device("cuda:0"))
    _assert_cpu_checkpoint(t)  # saved on the CPU: loadable anywhere
    # resume on the device continues from the checkpoint
    cfg = make_config("tiny", clips=("walk",), max_iterations=2,
                      env={"backend": "warp", "device": "cuda:0"})  # fmt: skip
    resumed = PPOTrainer(cfg, t.run_dir, resume=True, show_progress=False,
                         overrides=["max_iterations=3"])  # fmt: skip
    assert resumed.train()["iteration"] == 3
    _assert_on(resumed, torch.device("cuda:0"))


def test_gpu_trained_checkpoint_evaluates_and_plays_on_cpu(tmp_path):
    """A checkpoint trained on warp/CUDA: `eval --backend cpu` and the one-env tools run it here."""
    from polymimic.eval.evaluate import evaluate_checkpoint
    from polymimic.viz.rollout import load_policy

    t = _train(tmp_path, "cpu")
    path = t.ckpt_dir / "last.pt"
    data = torch.load(path, weights_only=True)
    del data["checksum"]  # edited by hand: no checksum to verify
    cfg = load_checkpoint(path)["config"]
    cfg["env"] = {**cfg["env"], "backend": "warp", "device": "cuda:7"}
    data["config"] = cfg if isinstance(data["config"], dict) else json.dumps(cfg)
    gpu_path = tmp_path / "gpu.pt"
    torch.save(data, gpu_path)
    on_cpu = evaluate_checkpoint(gpu_path, backend="cpu")
    reference = evaluate_checkpoint(path)
    assert on_cpu["clips"] == reference["clips"]
    if not torch.cuda.is_available():
        with pytest.raises(UserError):  # the trained-on device is not here: a clear error
            evaluate_checkpoint(gpu_path)
    env_cfg = load_policy(gpu_path).env_config()
    assert env_cfg.backend == "cpu" and env_cfg.device is None


@needs_warp
def test_distillation_on_the_warp_backend_keeps_tensors_on_its_device(tmp_path):
    from polymimic.learn.config import make_distill_config
    from polymimic.learn.distill import DistillTrainer

    experts = {}
    for clip in ("walk", "swing"):
        PPOTrainer(make_config("tiny", clips=(clip,)), tmp_path / clip, show_progress=False).train()
        experts[clip] = str(tmp_path / clip / "checkpoints" / "best.pt")
    cfg = make_distill_config(
        "smoke",
        clips=("walk", "swing"),
        experts=experts,
        dagger_ratio=0.5,
        env={"backend": "warp", "device": "cpu"},
    )
    trainer = DistillTrainer(cfg, tmp_path / "d", show_progress=False)
    assert trainer.train()["iteration"] == 2
    assert trainer.env.sim_info["backend"].startswith("mujoco_warp")
    for t in [*trainer.student.parameters(), *trainer.student.buffers(), trainer.data_obs]:
        assert t.device == trainer.device
    data = load_checkpoint(tmp_path / "d" / "checkpoints" / "last.pt")
    assert all(v.device.type == "cpu" for v in data["actor"].values())
