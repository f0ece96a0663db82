import numpy as np
import pytest

from polymimic import humanoid
from polymimic.dataset import resolve_clip
from polymimic.motion.clip import clip_from_qpos, load_clip
from polymimic.motion.mirror import (
    HINGE_SIGN,
    HINGE_SOURCE,
    MIRROR_BODY,
    mirror_clip,
    mirror_hinges,
    mirror_qpos,
)
from polymimic.rotations import heading_angle

REFLECT_QUAT = np.array([1.0, -1.0, 1.0, -1.0])  # (w, x, y, z) of M R M, M = diag(1, -1, 1)


def _same_rotation(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    return np.abs(np.sum(q1 * q2, axis=-1))  # |<q1, q2>| = 1 for the same rotation


def test_the_body_and_hinge_maps_swap_sides_and_are_their_own_inverse():
    names = humanoid.BODY_NAMES
    assert names[MIRROR_BODY[humanoid.BODY_INDEX["L_Hip"]]] == "R_Hip"
    assert names[MIRROR_BODY[humanoid.BODY_INDEX["R_Hand"]]] == "L_Hand"
    assert names[MIRROR_BODY[humanoid.BODY_INDEX["Head"]]] == "Head"
    assert [MIRROR_BODY[i] for i in MIRROR_BODY] == list(range(humanoid.NUM_BODIES))
    assert humanoid.JOINT_NAMES[HINGE_SOURCE[humanoid.JOINT_NAMES.index("L_Knee_y")]] == "R_Knee_y"
    assert HINGE_SIGN[humanoid.JOINT_NAMES.index("Torso_x")] == -1
    assert HINGE_SIGN[humanoid.JOINT_NAMES.index("Torso_y")] == 1
    q = np.random.default_rng(0).normal(size=(5, humanoid.NQ))
    np.testing.assert_array_equal(mirror_qpos(mirror_qpos(q)), q)
    np.testing.assert_array_equal(mirror_hinges(mirror_hinges(q[:, 7:])), q[:, 7:])


@pytest.fixture(scope="module")
def turn():
    """Two seconds of the left turn and their mirror."""
    clip = load_clip(resolve_clip("walk_turn_left"))
    short = clip_from_qpos("turn", clip.qpos[:60], clip.fps)
    return short, mirror_clip(short)


def test_mirrored_body_rotations_are_the_reflected_rotations_of_the_mirror_bodies(turn):
    clip, mirrored = turn
    want = clip.body_quat[:, list(MIRROR_BODY)] * REFLECT_QUAT
    assert _same_rotation(mirrored.body_quat, want).min() > 1 - 1e-9
    assert mirrored.name == "turn_mirrored" and mirrored.meta["mirrored_from"] == "turn"


def test_mirrored_body_positions_are_the_reflected_ones_within_the_skeletons_asymmetry(turn):
    clip, mirrored = turn
    reflect = np.array([1.0, -1.0, 1.0])
    # relative to the pelvis (the floor shift of the rebuilt clip moves every body alike)
    rel = clip.body_pos - clip.body_pos[:, :1]
    rel_m = mirrored.body_pos - mirrored.body_pos[:, :1]
    err = np.linalg.norm(rel_m - rel[:, list(MIRROR_BODY)] * reflect, axis=-1)
    assert 0 < err.max() < 0.05, err.max()  # the SMPL skeleton is nearly, not exactly, symmetric
    np.testing.assert_allclose(mirrored.qpos[:, :2], clip.qpos[:, :2] * (1, -1), atol=1e-12)
    assert abs(mirrored.qpos[:, 2] - clip.qpos[:, 2]).max() < 0.02  # re-grounded
    np.testing.assert_allclose(mirrored.qvel[:, 6:], mirror_hinges(clip.qvel[:, 6:]), atol=1e-9)


def test_a_left_turn_mirrors_into_a_right_turn():
    qpos = load_clip(resolve_clip("walk_turn_left")).qpos

    def heading_change(q) -> float:
        heading = np.unwrap(heading_angle(q[:, 3:7]))
        return float(heading[-1] - heading[0])

    left, right = heading_change(qpos), heading_change(mirror_qpos(qpos))
    assert left > 1.0 and right == pytest.approx(-left, abs=1e-9)


def test_motions_mirror_writes_the_mirrored_clip_and_refuses_a_bad_name_first(tmp_path, capsys):
    from polymimic.cli import main

    out = tmp_path / "mirrored"
    assert main(["motions", "mirror", "stand", "nonesuch", "--out", str(out)]) == 2
    assert "nonesuch" in capsys.readouterr().err and not out.exists()
    assert main(["motions", "mirror", "stand", "--out", str(out)]) == 0
    written = load_clip(out / "stand_mirrored.npz")
    stand = load_clip(resolve_clip("stand"))
    np.testing.assert_allclose(written.qpos[:, 7:], mirror_hinges(stand.qpos[:, 7:]), atol=1e-12)
    assert written.meta["mirrored_from"] == "stand"


def test_the_observation_map_gives_the_observation_of_the_reflected_state():
    import torch

    from polymimic.env.observations import mirror_obs_map, tracking_obs
    from polymimic.rotations import quat_to_matrix

    clip = load_clip(resolve_clip("walk_turn_left"))
    t = torch.tensor([10, 40, 70])  # three states, two future frames each
    ahead = torch.stack([t + 1, t + 2], dim=1)

    def arr(x):
        return torch.as_tensor(x, dtype=torch.float64)

    pos, quat = arr(clip.body_pos), arr(clip.body_quat)
    lin, ang = arr(clip.body_lin_vel), arr(clip.body_ang_vel)
    reflect, swap = torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64), list(MIRROR_BODY)
    m_quat = quat[:, swap] * torch.as_tensor(REFLECT_QUAT)
    original = tracking_obs(
        pos[t], quat_to_matrix(quat[t]), lin[t], ang[t], pos[ahead], quat[ahead],
        torch.full((3, 2), 0.1, dtype=torch.float64),
    )  # fmt: skip
    m_pos = pos[:, swap] * reflect
    mirrored = tracking_obs(
        m_pos[t], quat_to_matrix(m_quat[t]), (lin[:, swap] * reflect)[t],
        (-ang[:, swap] * reflect)[t],  # a pseudovector
        m_pos[ahead], m_quat[ahead], torch.full((3, 2), 0.1, dtype=torch.float64),
    )  # fmt: skip
    index, sign = mirror_obs_map(2)
    torch.testing.assert_close(sign.double() * original[:, index], mirrored, atol=1e-9, rtol=0)
    assert not torch.allclose(original, mirrored, atol=1e-3)  # the map is not the identity


def test_the_mirrored_walk_expert_tracks_the_mirrored_walk(tmp_path):
    """The mirror of a policy tracks the mirror of its clip (physics included: our skeleton
    is nearly symmetric), where the policy itself falls."""
    from polymimic.dataset import SHIPPED_EXPERTS
    from polymimic.eval.core import run_trials
    from polymimic.motion.clip import save_clip
    from polymimic.policy.loader import load_policy
    from polymimic.policy.mirrored import MirroredActor

    expert = load_policy(SHIPPED_EXPERTS / "walk.pt", backend="cpu")
    path = str(save_clip(mirror_clip(load_clip(resolve_clip("walk"))), tmp_path / "m.npz"))
    mirrored = MirroredActor(expert.actor, expert.trained_env_config.num_future)
    own = run_trials(expert.actor, expert.make_env(["walk"]))
    as_mirror = run_trials(mirrored, expert.make_env([path]))
    unmirrored = run_trials(expert.actor, expert.make_env([path]))
    assert float(own.gt_err_max[0]) < 0.1 and float(as_mirror.gt_err_max[0]) < 0.1
    assert float(as_mirror.gt_err[0]) < float(own.gt_err[0]) + 0.015
    assert float(unmirrored.gt_err_max[0]) > 0.5  # falls: the mirror is a different motion
