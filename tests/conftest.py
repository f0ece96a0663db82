"""Fixtures shared by the test files.

Helpers that tests call with their own arguments are fixtures that return the function
(``walk_clip(61)``, ``make_checkpoint(run_dir, overrides)``), so no test file imports another.
"""

import argparse
import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from polymimic import cli_viz, humanoid
from polymimic.env.check import demo_clip
from polymimic.errors import UserError
from polymimic.learn.config import make_config
from polymimic.learn.ppo import RolloutBuffer
from polymimic.learn.train import PPOTrainer
from polymimic.motion.clip import save_clip
from polymimic.motion.library import MotionLibrary

WALK_FRAMES = 31  # 1 s at 30 fps: 30 control steps


@pytest.fixture(scope="module")
def model():
    """The humanoid's MjModel, fresh for each test module."""
    return humanoid.load_model()


# -------------------------------------------------------------------------------- poses


def _synthetic_qpos(T: int = 40, fps: float = 30.0, seed: int = 0) -> np.ndarray:
    """(T, 76) smooth qpos: walking forward at 1.1 m/s, turning, limbs swinging."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] / fps
    qpos = np.zeros((T, humanoid.NQ))
    qpos[:, 0] = 1.1 * t[:, 0]
    qpos[:, 1] = 0.2 * np.sin(2 * t[:, 0])
    qpos[:, 2] = 1.0 + 0.05 * np.sin(5 * t[:, 0])
    eul = np.c_[1.2 * t, 0.15 * np.sin(3 * t), 0.1 * np.cos(2 * t)]
    qpos[:, 3:7] = Rotation.from_euler("zyx", eul).as_quat(scalar_first=True)
    qpos[:, 7:] = 0.5 * np.sin(2 * np.pi * rng.uniform(0.3, 1.2, 69) * t + rng.uniform(0, 6, 69))
    return qpos


@pytest.fixture(scope="session")
def synthetic_qpos():
    """``synthetic_qpos(T=40, fps=30.0, seed=0)``: (T, 76) smooth synthetic qpos."""
    return _synthetic_qpos


def _random_states(model, n: int, seed: int = 0, joint_std: float = 0.3, vel_std: float = 1.0):
    """(n, 76) qpos and (n, 75) qvel float64 tensors: the model's rest pose scattered in xy,
    a random yaw, joints and velocities normal around zero."""
    rng = np.random.default_rng(seed)
    q = np.tile(model.qpos0, (n, 1))
    q[:, :2] += rng.normal(0, 2.0, (n, 2))
    q[:, 7:] += rng.normal(0, joint_std, (n, humanoid.NUM_DOF))
    yaw = rng.uniform(-math.pi, math.pi, n)
    q[:, 3], q[:, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    qv = rng.normal(0, vel_std, (n, humanoid.NV))
    return torch.tensor(q), torch.tensor(qv)


@pytest.fixture(scope="session")
def random_states():
    """``random_states(model, n, seed=0, joint_std=0.3, vel_std=1.0) -> (qpos, qvel)``."""
    return _random_states


# -------------------------------------------------------------------------------- libraries


@pytest.fixture(scope="module")
def library():
    """A MotionLibrary of the 2 s demo clip."""
    return MotionLibrary([demo_clip()])


@pytest.fixture(scope="module")
def library2():
    """A MotionLibrary of the 2 s demo clip and a 1 s one, "demo_short"."""
    return MotionLibrary([demo_clip(), demo_clip("demo_short", seconds=1.0)])


# -------------------------------------------------------------------------------- a tiny run


def _walk_clip(num_frames: int = WALK_FRAMES):
    # Imported here: importing polymimic.viz.render picks the GL backend (MUJOCO_GL), which
    # only the test modules that render should do.
    from polymimic.viz.render import demo_clip as render_demo_clip

    return dataclasses.replace(render_demo_clip(num_frames), name="walk")


@pytest.fixture(scope="session")
def walk_clip():
    """``walk_clip(num_frames=31)``: a synthetic walk Clip named "walk" (30 fps)."""
    return _walk_clip


def _make_data_dir(root):
    root.mkdir(parents=True, exist_ok=True)
    (root / "dataset.toml").write_text('[[clip]]\nname = "walk"\nsource = "raw/walk.bvh"\n')
    save_clip(_walk_clip(), root / "clips" / "walk.npz")
    return root


@pytest.fixture(scope="session")
def make_data_dir():
    """``make_data_dir(root)``: a POLYMIMIC_DATA folder whose spec names one clip, "walk",
    imported as the synthetic walk."""
    return _make_data_dir


def _make_checkpoint(run_dir, overrides=()):
    cfg = make_config("tiny", list(overrides), clips=("walk",))
    cfg.threads = 1
    trainer = PPOTrainer(cfg, run_dir, show_progress=False)
    env = trainer.env
    buf = RolloutBuffer(cfg.ppo.horizon, cfg.num_envs, env.obs_dim, env.act_dim)
    trainer.collect(buf, env.reset())
    trainer.ppo.update(buf)
    trainer.tb.close()
    return trainer.save()


@pytest.fixture(scope="session")
def make_checkpoint():
    """``make_checkpoint(run_dir, overrides=())``: a real checkpoint from PPOTrainer ("tiny"
    preset, one collect + PPO update, no eval). Needs POLYMIMIC_DATA at a make_data_dir."""
    return _make_checkpoint


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """make_data_dir's folder, as POLYMIMIC_DATA for the whole test module."""
    root = _make_data_dir(tmp_path_factory.mktemp("data"))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("POLYMIMIC_DATA", str(root))
        yield root


@pytest.fixture(scope="module")
def checkpoint(data_dir, tmp_path_factory):
    """A tiny expert of the walk clip with residual actions: a near-zero policy holds the
    reference pose, so the body walks a bit."""
    return _make_checkpoint(tmp_path_factory.mktemp("run") / "run", ["env.action_mode=residual"])


def _cli(argv) -> int:
    parser = argparse.ArgumentParser(prog="polymimic")
    cli_viz.add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except UserError as e:
        print(f"polymimic: error: {e}")
        return 2
    return 0


@pytest.fixture(scope="session")
def cli():
    """``cli(argv) -> exit code``: one of polymimic.cli_viz's commands as `polymimic` runs it
    (UserError -> 2)."""
    return _cli


# Committed figures are reproduced on another CPU only approximately: torch's GEMM kernels sum in
# an order that depends on the instruction set (AVX-512 vs AVX2) and on the batch's row count,
# and a closed-loop rollout carries those last bits on. Measured on an AVX2 EPYC against the old
# Table 1 as recorded on the machine before: successes all equal; gt_err per clip within 1e-4 m
# on most tracked clips, 2.6e-3 m on a walk that the policy barely holds, 3e-3 m on a clip it
# falls on. Evaluating twice on one machine is bitwise the same (tests/test_perturb.py).
TRACKED_CLIP_GT_ATOL = 5e-3
FALLEN_CLIP_GT_ATOL = 2e-2


def _assert_reproduces(fresh: dict, saved: dict) -> None:
    """``fresh`` (an evaluation now) reproduces ``saved`` (a committed one, ``evaluate_*``'s
    dict): every clip's success and, where recorded, its robust success to one trial; gt_err
    within the cross-machine tolerances above."""
    assert fresh["success"] == saved["success"]
    for clip, c in saved["clips"].items():
        f = fresh["clips"][clip]
        assert f["success"] == c["success"], clip
        atol = TRACKED_CLIP_GT_ATOL if c["success"] else FALLEN_CLIP_GT_ATOL
        assert f["gt_err"] == pytest.approx(c["gt_err"], abs=atol), clip
        if "robust_success" in c:
            trials = saved["perturbed_eval"]["trials"]
            assert abs(f["robust_success"] - c["robust_success"]) <= 1 / trials + 1e-9, clip
            assert f["robust_gt_err"] == pytest.approx(c["robust_gt_err"], abs=FALLEN_CLIP_GT_ATOL)


@pytest.fixture(scope="session")
def assert_reproduces():
    """``assert_reproduces(fresh, saved)``: a committed evaluation reproduced, on any CPU."""
    return _assert_reproduces
