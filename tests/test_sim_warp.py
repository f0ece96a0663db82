"""The MuJoCo Warp backend against the mujoco.batch one: parity, set_state, conventions, divergence.

Runs on warp's CPU device (and on cuda:0 too where one exists). Skipped when mujoco_warp is not
installed. The first run JIT-compiles warp's kernels for this model (~45 s of a 56 s run on
the 2-core box); later runs load them from warp's kernel cache (~/.cache/warp): ~13 s.

Parity, measured (fp32 MuJoCo Warp vs fp64 MuJoCo, 4 envs standing on the floor and swinging
their limbs after the demo clip, 50 control steps = 200 physics steps): max |dqpos| 3e-6,
|dqvel| 3e-5, body positions 5e-6 m, origin velocities 2.4e-5 m/s / 5.5e-5 rad/s, actuator
forces 3.5e-3 N m. Asserted with ~30x headroom. (A chaotic fall amplifies the fp32 rounding:
the same clip at full amplitude knocks 3 of 4 envs over and they end 9e-3 apart in qpos.)
"""

import mujoco
import numpy as np
import pytest
import torch

from polymimic import humanoid
from polymimic.env.check import demo_clip
from polymimic.errors import UserError
from polymimic.motion.library import MotionLibrary
from polymimic.sim.base import SimBackend, SimConfig, make_sim
from polymimic.sim.cpu import CpuSim
from polymimic.sim.warp import WarpSim, cuda_available, warp_available

pytestmark = pytest.mark.skipif(not warp_available(), reason="mujoco_warp is not installed")

N = 4
CFG = SimConfig(nthread=1)
DEVICES = ["cpu"] + (["cuda:0"] if cuda_available() else [])
TOL = {"qpos": 1e-4, "qvel": 1e-3, "pos": 1e-4, "lin": 1e-3, "ang": 2e-3, "force": 0.1}


@pytest.fixture(scope="module", params=DEVICES)
def sim(request):
    return WarpSim(N, CFG, device=request.param)


@pytest.fixture(scope="module")
def cpu():
    return CpuSim(N, CFG)


def standing_motion(amp: float = 0.5):
    """Initial states and a per-step target function: the demo clip's limb swings at ``amp``,
    standing in place (root at rest at the default height), a different phase per env."""
    lib = MotionLibrary([demo_clip()])
    clip = torch.zeros(N, dtype=torch.long)
    t0 = torch.tensor([0.0, 0.3, 0.6, 0.9], dtype=torch.float64)
    st = lib.state(clip, t0)
    q, qv = st.qpos.double().clone(), st.qvel.double().clone()
    q[:, 2] = humanoid.load_model().qpos0[2]
    qv[:, :6] = 0.0
    q[:, 7:] *= amp
    qv[:, 6:] *= amp

    def targets(k: int) -> torch.Tensor:
        return lib.state(clip, t0 + (k + 1) * CFG.control_dt).dof_pos.float() * amp

    return q, qv, targets


def max_err(a, b) -> float:
    return float((a.detach().cpu().double() - b.detach().cpu().double()).abs().max())


def test_interface_and_dtypes(sim):
    assert isinstance(sim, SimBackend)
    dev = torch.device(sim.device)
    assert sim.qpos.shape == (N, humanoid.NQ) and sim.qvel.shape == (N, humanoid.NV)
    assert sim.ctrl.shape == (N, humanoid.NUM_DOF)
    assert sim.body_pos.shape == (N, humanoid.NUM_BODIES, 3)
    assert sim.body_rotmat.shape == (N, humanoid.NUM_BODIES, 3, 3)
    for t in (sim.qpos, sim.body_pos, sim.body_lin_vel, sim.actuator_force):
        assert t.device == dev and t.dtype == torch.float32
    info = sim.info()
    assert info["precision"] == "float32" and info["substeps"] == CFG.substeps
    assert sim.control_dt == pytest.approx(1 / 30)


def test_state_views_are_zero_copy(sim):
    import warp as wp

    sim.qpos[1, 2] = 1.2345
    assert wp.to_torch(sim.wp_data.qpos)[1, 2] == pytest.approx(1.2345)
    assert sim.wp_data.qpos.numpy()[1, 2] == pytest.approx(1.2345)


def test_parity_with_the_cpu_backend(sim, cpu):
    """Same initial states, same PD targets, 50 control steps: fp32 warp vs fp64 mujoco."""
    q, qv, targets = standing_motion()
    ids = torch.arange(N)
    sim.set_state(ids, q, qv)
    cpu.set_state(ids, q, qv)
    assert max_err(sim.body_pos, cpu.body_pos) < 1e-5
    assert max_err(sim.body_quat, cpu.body_quat) < 1e-5
    worst = dict.fromkeys(TOL, 0.0)
    for k in range(50):
        tgt = targets(k)
        assert not sim.step(tgt.to(sim.device)).any()
        assert not cpu.step(tgt).any()
        pairs = {
            "qpos": (sim.qpos, cpu.qpos),
            "qvel": (sim.qvel, cpu.qvel),
            "pos": (sim.body_pos, cpu.body_pos),
            "lin": (sim.body_lin_vel, cpu.body_lin_vel),
            "ang": (sim.body_ang_vel, cpu.body_ang_vel),
            "force": (sim.actuator_force, cpu.actuator_force),
        }
        for name, (a, b) in pairs.items():
            worst[name] = max(worst[name], max_err(a, b))
    assert all(worst[k] < TOL[k] for k in TOL), worst
    assert max_err(sim.body_rotmat, cpu.body_rotmat) < 1e-4
    assert float(cpu.qpos[:, 2].min()) > 0.8  # still standing: the comparison is not of a fall


def test_set_state_of_a_subset(sim, cpu, random_states):
    q, qv = random_states(sim.model, N, seed=1)
    all_ids = torch.arange(N)
    sim.set_state(all_ids, q, qv)
    cpu.set_state(all_ids, q, qv)
    sim.step(q[:, 7:].float().to(sim.device))  # move everyone, fill warm starts and time
    before_q, before_pos = sim.qpos.clone(), sim.body_pos.clone()
    q2, qv2 = random_states(sim.model, N, seed=2)
    sub = torch.tensor([1, 3])
    sim.set_state(sub, q2[sub], qv2[sub])
    cpu.set_state(sub, q2[sub], qv2[sub])
    keep = [0, 2]
    assert torch.equal(sim.qpos[keep], before_q[keep])
    assert torch.equal(sim.body_pos[keep], before_pos[keep])
    assert max_err(sim.qpos[sub], q2[sub]) < 1e-6
    assert max_err(sim.qvel[sub], qv2[sub]) < 1e-6
    assert max_err(sim.ctrl[sub], q2[sub, 7:]) < 1e-6  # PD holds the pose
    time = sim._time.cpu()
    assert time[sub].eq(0).all() and time[keep].gt(0).all()
    assert sim._warmstart[sub].eq(0).all()
    # forward=True: their kinematics and velocities equal the fp64 backend's
    for name in ("body_pos", "body_quat", "body_lin_vel", "body_ang_vel"):
        assert max_err(getattr(sim, name)[sub], getattr(cpu, name)[sub]) < 1e-4, name
    # forward=False: body tensors stay stale until the next forward/step
    stale = sim.body_pos.clone()
    sim.set_state(sub, q[sub], qv[sub], forward=False)
    assert torch.equal(sim.body_pos, stale)
    sim.forward()
    cpu.set_state(sub, q[sub], qv[sub])
    assert max_err(sim.body_pos[sub], cpu.body_pos[sub]) < 1e-5


def test_body_velocities_are_those_of_the_body_origin(sim, random_states):
    """Same convention as cpu.py: mj_objectVelocity(mjOBJ_XBODY), world frame, after set_state
    and after a step."""
    q, qv = random_states(sim.model, N, seed=3)
    sim.set_state(torch.arange(N), q, qv)
    data = mujoco.MjData(sim.model)
    res = np.zeros(6)
    for stepped in (False, True):
        if stepped:
            sim.step(q[:, 7:].float().to(sim.device))
        for i in range(N):
            data.qpos[:] = sim.qpos[i].cpu().double().numpy()
            data.qvel[:] = sim.qvel[i].cpu().double().numpy()
            mujoco.mj_forward(sim.model, data)
            np.testing.assert_allclose(sim.body_pos[i].cpu(), data.xpos[1:], atol=1e-5)
            np.testing.assert_allclose(sim.body_quat[i].cpu(), data.xquat[1:], atol=1e-5)
            np.testing.assert_allclose(
                sim.body_rotmat[i].reshape(-1, 9).cpu(), data.xmat[1:], atol=1e-5
            )
            for b in range(humanoid.NUM_BODIES):
                mujoco.mj_objectVelocity(sim.model, data, mujoco.mjtObj.mjOBJ_XBODY, b + 1, res, 0)
                np.testing.assert_allclose(sim.body_ang_vel[i, b].cpu(), res[:3], atol=1e-4)
                np.testing.assert_allclose(sim.body_lin_vel[i, b].cpu(), res[3:], atol=1e-4)


def test_divergence_resets_only_that_env_and_is_counted(sim, random_states):
    twin = WarpSim(N, CFG, device=sim.device, graphs=False)  # also: graphs == eager
    q, qv = random_states(sim.model, N, seed=4)
    for s in (sim, twin):
        s.set_state(torch.arange(N), q, qv)
    count = sim.divergence_count
    sim.qvel[2, 10] = float("nan")
    tgt = q[:, 7:].float().to(sim.device)
    diverged = sim.step(tgt)
    twin.step(tgt)
    assert diverged.device == torch.device(sim.device)
    assert diverged.tolist() == [False, False, True, False]
    assert sim.divergence_count == count + 1
    for t in (sim.qpos, sim.qvel, sim.body_pos, sim.body_lin_vel, sim.actuator_force):
        assert torch.isfinite(t).all()
    qpos0 = torch.as_tensor(sim.model.qpos0, dtype=torch.float32, device=sim.device)
    assert torch.equal(sim.qpos[2], qpos0) and sim.qvel[2].eq(0).all()  # model default
    keep = [0, 1, 3]
    assert max_err(sim.qpos[keep], twin.qpos[keep]) < 1e-6  # the others are untouched
    assert max_err(sim.body_lin_vel[keep], twin.body_lin_vel[keep]) < 1e-5
    # huge (finite) values count too
    sim.qvel[0, 6] = 1e6
    assert sim.step(tgt)[0]
    assert sim.divergence_count == count + 2
    assert not sim.step(tgt).any()


def test_reset_by_mask(sim, random_states):
    q, qv = random_states(sim.model, N, seed=5)
    sim.set_state(torch.arange(N), q, qv)
    sim.reset(torch.tensor([1]))
    qpos0 = torch.as_tensor(sim.model.qpos0, dtype=torch.float32, device=sim.device)
    assert torch.equal(sim.qpos[1], qpos0) and sim.ctrl[1].eq(0).all()
    assert max_err(sim.qpos[[0, 2, 3]], q[[0, 2, 3]]) < 1e-6
    sim.reset()
    assert torch.equal(sim.qpos, qpos0.expand(N, -1))


def test_make_sim_and_device_errors():
    assert isinstance(make_sim(2, CFG, backend="cpu"), CpuSim)
    with pytest.raises(UserError, match="unknown sim backend"):
        make_sim(2, CFG, backend="gpu")
    with pytest.raises(UserError, match="device"):
        make_sim(2, CFG, backend="cpu", device="cuda:0")
    with pytest.raises(UserError, match="warp device"):
        WarpSim(2, CFG, device="tpu")
    if not cuda_available():
        with pytest.raises(UserError, match="CUDA"):
            make_sim(2, CFG, backend="warp", device="cuda")


def test_backend_warp_trains_the_walk_expert_for_a_few_epochs_on_cpu(tmp_path):
    from polymimic.learn.config import make_config
    from polymimic.learn.train import PPOTrainer
    from polymimic.policy.checkpoint import load_checkpoint

    env = {"backend": "warp", "device": "cpu"}
    cfg = make_config("tiny", ["max_iterations=3"], clips=("walk",), env=env)
    trainer = PPOTrainer(cfg, tmp_path / "run", show_progress=False)
    assert type(trainer.env.sim).__name__ == "WarpSim"
    summary = trainer.train()
    assert summary["iteration"] == 3
    data = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert (
        data["sim"]["backend"].startswith("mujoco_warp") and data["sim"]["precision"] == "float32"
    )
