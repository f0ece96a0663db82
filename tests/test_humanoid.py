import mujoco
import numpy as np
import pytest

from polymimic import humanoid
from polymimic.sim.base import SimConfig
from polymimic.sim.cpu import build_model


def test_counts(model):
    assert model.nbody == 25  # world + 24
    assert model.njnt == 1 + 69
    assert (model.nq, model.nv, model.nu) == (76, 75, 69)
    assert len(humanoid.JOINT_NAMES) == humanoid.NUM_DOF == 69
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE


def test_body_order_matches_reference_table(model):
    names = [model.body(i).name for i in range(1, model.nbody)]
    assert names == list(humanoid.BODY_NAMES)
    parents = [int(model.body_parentid[i]) - 1 for i in range(1, model.nbody)]
    assert parents == [
        -1,
        0,
        1,
        2,
        3,
        0,
        5,
        6,
        7,
        0,
        9,
        10,
        11,
        12,
        11,
        14,
        15,
        16,
        17,
        11,
        19,
        20,
        21,
        22,
    ]
    assert humanoid.SMPL_TO_MJCF == (
        0,
        1,
        5,
        9,
        2,
        6,
        10,
        3,
        7,
        11,
        4,
        8,
        12,
        14,
        19,
        13,
        15,
        20,
        16,
        21,
        17,
        22,
        18,
        23,
    )
    assert humanoid.MJCF_TO_SMPL == tuple(np.argsort(humanoid.SMPL_TO_MJCF))


def test_mass_in_expected_range(model):
    # SMPLSim densities give 71.8 kg; a neutral adult is 60-80 kg.
    assert 70.0 < model.body_mass.sum() < 73.5


def test_tpose_heights(model):
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    ids = humanoid.humanoid_geom_ids(model)
    lowest = humanoid.geom_lowest_z(model, data.geom_xpos, data.geom_xmat, ids).min()
    assert abs(lowest) < 1e-3  # feet on the floor at qpos0
    assert data.xpos[1, 2] == pytest.approx(0.937, abs=0.005)  # pelvis
    assert data.xpos[model.body("Head").id, 2] == pytest.approx(1.513, abs=0.005)


def test_left_is_plus_y_and_forward_is_plus_x(model):
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert data.xpos[model.body("L_Hip").id, 1] > 0.05
    assert data.xpos[model.body("R_Hip").id, 1] < -0.05
    assert data.xpos[model.body("L_Toe").id, 0] > data.xpos[model.body("L_Ankle").id, 0] + 0.1


def test_actuation_is_pd_with_gain_table(model):
    assert np.all(model.actuator_gear[:, 0] == 1.0)  # not ProtoMotions' gear=500 trap
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], humanoid.KP)
    np.testing.assert_allclose(model.actuator_biasprm[:, 1], -humanoid.KP)
    np.testing.assert_allclose(model.actuator_biasprm[:, 2], -humanoid.KD)
    assert np.all(model.jnt_stiffness == 0) and np.all(model.dof_damping == 0)
    np.testing.assert_allclose(model.dof_armature[6:], humanoid.ARMATURE)
    kp = dict(zip(humanoid.JOINT_NAMES, humanoid.KP, strict=True))
    assert kp["L_Knee_x"] == 800 and kp["Chest_y"] == 1000 and kp["R_Wrist_z"] == 300
    assert kp["L_Toe_z"] == 500 and kp["Head_x"] == 500


def test_pd_holds_tpose_standing():
    """The simulated model (default SimConfig: 1/60 s, hinge armature 0.15) stands in the
    T-pose for 2 s; the bare MJCF (armature 0.02) at 1/60 s sinks below 0.9 m."""
    model = build_model(SimConfig())
    data = mujoco.MjData(model)
    for _ in range(120):
        mujoco.mj_step(model, data)
    assert data.qpos[2] > 0.9
    assert np.all(np.isfinite(data.qpos))


def test_contact_exclusions(model):
    pairs = {
        tuple(sorted((model.body(int(a)).name, model.body(int(b)).name)))
        for a, b in zip(
            model.exclude_signature >> 16, model.exclude_signature & 0xFFFF, strict=True
        )
    }
    assert ("Chest", "Torso") in pairs and ("L_Knee", "R_Toe") in pairs
    assert len(pairs) == len(humanoid.CONTACT_EXCLUSIONS)


def test_ghost_model_has_second_copy_without_collisions():
    m = humanoid.load_model(ghost=True)
    assert m.nq == 152 and m.nu == 69
    g = m.geom("ghost_Pelvis")
    assert m.geom_contype[g.id] == 0 and m.geom_conaffinity[g.id] == 0


def test_cli_writes_mjcf(tmp_path):
    from polymimic.cli import main

    out = tmp_path / "smpl.xml"
    assert main(["humanoid", "--out", str(out)]) == 0
    m = mujoco.MjModel.from_xml_path(str(out))
    assert m.nu == 69
