"""The mujoco.batch backend: actuation, kinematics/velocity conventions, stability, divergence."""

import mujoco
import numpy as np
import pytest
import torch

from polymimic import humanoid
from polymimic.dataset import resolve_clip
from polymimic.errors import UserError
from polymimic.motion.clip import load_clip
from polymimic.sim.base import SimBackend, SimConfig, stability_warning
from polymimic.sim.cpu import CpuSim, build_model, check_actuators


def test_actuators_have_unit_gear_and_tabulated_gains():
    model = build_model(SimConfig())
    assert np.all(model.actuator_gear[:, 0] == 1.0)
    assert np.all(model.actuator_gear[:, 1:] == 0.0)
    check_actuators(model)
    # the ProtoMotions trap: gear 500 on a position actuator scales target and gains by 500
    model.actuator_gear[:, 0] = 500.0
    with pytest.raises(RuntimeError, match="gear"):
        check_actuators(model)


def test_ctrl_is_the_pd_target_in_radians(random_states):
    sim = CpuSim(1)
    q, qv = random_states(sim.model, 1, joint_std=0.0, vel_std=0.0)
    sim.set_state([0], q, qv)
    j = humanoid.JOINT_NAMES.index("L_Knee_y")
    sim.ctrl[0, j] = 0.1  # 0.1 rad above the current angle (0), at zero velocity
    sim.batch.forward(stage=mujoco.mjtStage.mjSTAGE_ACC)
    sim.forward()  # refresh the tensors
    force = sim.batch.bind("actuator_force")[0]
    assert force[j] == pytest.approx(humanoid.KP[j] * 0.1, rel=1e-9)


def test_torque_limit_option():
    assert np.all(build_model(SimConfig()).actuator_forcelimited == 0)
    m = build_model(SimConfig(torque_limit=humanoid.TORQUE_LIMIT))
    assert np.all(m.actuator_forcelimited == 1)
    assert np.allclose(m.actuator_forcerange, [-500.0, 500.0])


def test_sim_config_defaults_and_validation():
    cfg = SimConfig()
    assert cfg.substeps == 2 and cfg.timestep == pytest.approx(1 / 60) and cfg.armature == 0.15
    assert cfg.control_dt == pytest.approx(1 / 30)
    d = cfg.to_dict()
    assert d["control_hz"] == pytest.approx(30.0)
    assert SimConfig.from_dict(d) == cfg
    with pytest.raises(UserError, match="substep"):
        SimConfig.from_dict({"substep": 2})
    for bad in (dict(timestep=0.0), dict(substeps=0), dict(substeps=1.5), dict(torque_limit=-1)):
        with pytest.raises(UserError):
            SimConfig(**bad)
    with pytest.raises(UserError):
        CpuSim(0)


def test_default_physics_survives_random_pd_targets():
    """The stability test at the default rate: PD targets = walk's first pose + U(+-1 rad),
    redrawn every control step, 32 envs x 2 s: no env diverges (at 1/60 s with the MJCF's
    armature 0.02, 30 % do; see polymimic/sim/cpu.py)."""
    n, rng = 32, np.random.default_rng(0)
    sim = CpuSim(n)
    assert sim.model.opt.timestep == pytest.approx(1 / 60) and sim.substeps == 2
    assert np.allclose(sim.model.dof_armature[6:], 0.15)
    q0 = torch.as_tensor(load_clip(resolve_clip("walk")).qpos[0], dtype=torch.float64)
    sim.set_state(torch.arange(n), q0.expand(n, -1).clone(), torch.zeros(n, sim.qvel.shape[1]))
    for _ in range(60):
        targets = q0[7:] + torch.as_tensor(rng.uniform(-1.0, 1.0, (n, 69)))
        assert not sim.step(targets.float()).any()
    assert sim.divergence_count == 0


def test_stability_warning_names_the_measured_rate():
    assert stability_warning(SimConfig()) is None
    assert stability_warning(SimConfig(timestep=1 / 120, substeps=4, armature=0.02)) is None
    assert stability_warning(SimConfig(timestep=1 / 90, substeps=3, armature=0.15)) is None
    assert "30 %" in stability_warning(SimConfig(armature=0.02))
    assert "not known to be stable" in stability_warning(SimConfig(timestep=1 / 30, substeps=1))


def test_kinematics_and_velocities_match_mujoco(random_states):
    """Body origin velocities equal mj_objectVelocity(mjOBJ_XBODY), after set_state and step."""
    n = 3
    sim = CpuSim(n)
    assert isinstance(sim, SimBackend)
    q, qv = random_states(sim.model, n)
    sim.set_state(torch.arange(n), q, qv)
    data = mujoco.MjData(sim.model)
    res = np.zeros(6)
    for stepped in (False, True):
        if stepped:
            sim.step(q[:, 7:].float())
        for i in range(n):
            data.qpos[:] = sim.qpos[i].numpy()
            data.qvel[:] = sim.qvel[i].numpy()
            mujoco.mj_forward(sim.model, data)
            np.testing.assert_allclose(sim.body_pos[i], data.xpos[1:], atol=1e-5)
            np.testing.assert_allclose(sim.body_quat[i], data.xquat[1:], atol=1e-6)
            np.testing.assert_allclose(sim.body_rotmat[i].reshape(-1, 9), data.xmat[1:], atol=1e-6)
            for b in range(humanoid.NUM_BODIES):
                mujoco.mj_objectVelocity(sim.model, data, mujoco.mjtObj.mjOBJ_XBODY, b + 1, res, 0)
                np.testing.assert_allclose(sim.body_ang_vel[i, b], res[:3], atol=1e-4)
                np.testing.assert_allclose(sim.body_lin_vel[i, b], res[3:], atol=1e-4)


def test_state_views_are_zero_copy():
    sim = CpuSim(2)
    sim.qpos[1, 2] = 1.2345
    assert sim.batch.bind("qpos")[1, 2] == 1.2345
    assert sim.qpos.dtype == torch.float64 and sim.body_pos.dtype == torch.float32


def test_pd_holds_a_reference_pose_without_divergence(random_states):
    """Hold the standing pose (targets = its hinge angles) for 3 s: no divergence, no blow-up."""
    n = 4
    sim = CpuSim(n)
    q, qv = random_states(sim.model, n, joint_std=0.0, vel_std=0.0)
    sim.set_state(torch.arange(n), q, qv)
    targets = q[:, 7:].float()
    max_qvel = 0.0
    for _ in range(90):
        diverged = sim.step(targets)
        assert not diverged.any()
        max_qvel = max(max_qvel, float(sim.qvel.abs().max()))
    assert sim.divergence_count == 0
    assert max_qvel < 20.0
    assert torch.isfinite(sim.body_pos).all()


def test_divergence_resets_only_that_env_and_is_counted(random_states):
    n = 4
    sim, twin = CpuSim(n), CpuSim(n)
    q, qv = random_states(sim.model, n)
    for s in (sim, twin):
        s.set_state(torch.arange(n), q, qv)
    sim.qvel[2, 10] = float("nan")
    diverged = sim.step(q[:, 7:].float())
    twin.step(q[:, 7:].float())
    assert diverged.tolist() == [False, False, True, False]
    assert sim.divergence_count == 1
    assert torch.isfinite(sim.qpos).all() and torch.isfinite(sim.qvel).all()
    assert torch.isfinite(sim.body_pos).all() and torch.isfinite(sim.body_lin_vel).all()
    keep = [0, 1, 3]
    assert torch.equal(sim.qpos[keep], twin.qpos[keep])  # the others are untouched
    # huge (finite) values count too
    sim.qvel[0, 6] = 1e6
    assert sim.step(q[:, 7:].float())[0]
    assert sim.divergence_count == 2
    assert not sim.step(q[:, 7:].float()).any()
