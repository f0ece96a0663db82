"""Quality metrics against hand-computed values on synthetic clips, and the shipped-set wiring."""

import shutil

import numpy as np
import pytest

from polymimic import humanoid
from polymimic.dataset import SHIPPED_DATA
from polymimic.errors import UserError
from polymimic.motion import quality
from polymimic.motion.clip import clip_from_qpos, forward_kinematics
from polymimic.motion.retarget import FOOT_POINTS, ScaledSource

FPS = 30.0
T = 20
RAW = SHIPPED_DATA / "raw" / "accad_female1"


def _standing_qpos(speed_x=0.0):
    qpos = np.zeros((T, humanoid.NQ))
    qpos[:, 0] = speed_x * np.arange(T) / FPS
    qpos[:, 2] = humanoid.TPOSE_PELVIS_HEIGHT
    qpos[:, 3] = 1.0
    return qpos


def _source(joints: dict[str, np.ndarray], planted: np.ndarray) -> ScaledSource:
    names = list(joints)
    pos = np.stack([joints[n] for n in names], 1)
    return ScaledSource(
        names=names,
        level_pos=pos,
        level_rot=np.broadcast_to(np.eye(3), (*pos.shape[:2], 3, 3)),
        positions=pos,
        scale=1.0,
        dz=0.0,
        tilt=np.eye(3),
        floor_slope=(0.0, 0.0),
        planted=planted,
        fps=FPS,
    )


def _source_like(clip, offsets=None, planted=None, speed_x=None):
    """A source whose keypoint joints sit on the clip's bodies (plus offsets)."""
    offsets = offsets or {}
    joints = {}
    for body, joint in quality.KEYPOINT_SOURCE.items():
        p = clip.body_pos[:, humanoid.BODY_INDEX[body]] + offsets.get(body, 0.0)
        if speed_x is not None:
            p = p.copy()
            p[:, 0] = p[0, 0] + speed_x * np.arange(T) / FPS
        joints[joint] = p
    if planted is None:
        planted = np.zeros((T, len(FOOT_POINTS)), dtype=bool)
    return _source(joints, planted)


def test_skating_of_a_sliding_foot(model):
    clip = clip_from_qpos("slide", _standing_qpos(speed_x=0.5), FPS, model=model)
    planted = np.zeros((T, 4), dtype=bool)
    planted[5:15] = True
    row = quality.check_clip(clip, _source_like(clip, planted=planted, speed_x=0.1), model)
    assert row["planted_frames"] == 40
    assert row["skate_cm_s"] == pytest.approx(50.0, abs=1e-6)
    assert row["source_skate_cm_s"] == pytest.approx(10.0, abs=1e-6)
    assert row["goals"]["skating"] is False and row["ok"] is False
    assert 0 <= row["plant_height_cm"] < 0.3  # T-pose feet boxes are within 3 mm of the floor


def test_keypoint_error_and_clean_clip(model):
    clip = clip_from_qpos("stand", _standing_qpos(), FPS, model=model)
    feet = {b: np.array([0.0, 0.03, 0.0]) for b in ("L_Ankle", "R_Ankle", "L_Toe", "R_Toe")}
    hands = {"L_Hand": np.array([0.0, 0.0, 0.06]), "R_Hand": np.array([0.0, 0.0, 0.06])}
    planted = np.ones((T, 4), dtype=bool)
    row = quality.check_clip(clip, _source_like(clip, {**feet, **hands}, planted), model)
    assert row["kp_feet_cm"] == pytest.approx(3.0, abs=1e-6)
    assert row["kp_hands_cm"] == pytest.approx(6.0, abs=1e-6)
    assert row["kp_head_cm"] == pytest.approx(0.0, abs=1e-6)
    assert row["goals"] == {
        "penetration": True,
        "floating": True,
        "support": True,
        "speed": True,
        "jumps": True,
        "skating": True,
        "keypoints": False,  # hands 6 cm > 5 cm
    }
    assert row["skate_cm_s"] == pytest.approx(0.0, abs=1e-9)
    assert row["penetration_cm"] == pytest.approx(0.0, abs=1e-9)
    assert row["max_jump_deg"] == 0.0


def test_penetration_depth(model):
    qpos = _standing_qpos()
    *_, lowest = forward_kinematics(model, qpos[:1])
    qpos[:, 2] -= lowest.min() + 0.03  # lowest geometry point 3 cm below the floor
    clip = clip_from_qpos("sunk", qpos, FPS, place_on_floor=False, model=model)
    row = quality.check_clip(clip, None, model)
    assert row["penetration_cm"] == pytest.approx(3.0, abs=1e-6)
    plausible = {"floating": True, "support": True, "speed": True}
    assert row["goals"] == {"penetration": False, "jumps": True, **plausible} and not row["ok"]


def test_largest_joint_jump():
    qpos = _standing_qpos()
    j = humanoid.JOINT_NAMES.index("L_Knee_y")
    qpos[6:, 7 + j] = np.radians(40.0)
    half = np.radians(35.0) / 2
    qpos[10:, 3:7] = [np.cos(half), 0.0, 0.0, np.sin(half)]  # a 35 degree yaw step
    deg, where, t = quality.max_jump(qpos)
    assert deg == pytest.approx(40.0) and (where, t) == ("L_Knee_y", 5)
    qpos[6:, 7 + j] = 0.0
    deg, where, t = quality.max_jump(qpos)
    assert deg == pytest.approx(35.0) and (where, t) == ("root", 9)


def test_format_table():
    good = {
        "name": "walk", "frames": 230, "penetration_cm": 0.0, "skate_cm_s": 1.2,
        "source_skate_cm_s": 4.3, "plant_height_cm": 0.1, "kp_feet_cm": 1.0,
        "kp_hands_cm": 0.7, "kp_head_cm": 1.1, "max_jump_deg": 10.4, "ok": True,
        "goals": {"penetration": True, "skating": True, "keypoints": True, "jumps": True},
    }  # fmt: skip
    bad = dict(good, name="crawl", max_jump_deg=33.3, ok=False)
    bad["goals"] = dict(good["goals"], jumps=False)
    missing = {"name": "swing", "error": "clips/swing.npz: no such clip file", "ok": False}
    text = quality.format_table([good, bad, missing])
    lines = text.splitlines()
    assert lines[0].startswith("clip") and set(lines[1]) <= {"-", " "}
    assert len({len(line) for line in lines[:5]}) == 1  # aligned
    assert "33.3!" in lines[3] and "!" not in lines[2]
    assert "swing: clips/swing.npz: no such clip file" in text


def test_check_shipped_on_a_small_dataset(tmp_path, monkeypatch):
    from polymimic.motion.importer import import_shipped

    (tmp_path / "raw").mkdir()
    shutil.copy(RAW / "Female1_B03_Walk1.bvh", tmp_path / "raw" / "walk.bvh")
    spec = '[[clip]]\nname = "w"\nsource = "raw/walk.bvh"\nstart_s = 0.2\nend_s = 0.8\n'
    (tmp_path / "dataset.toml").write_text(spec)
    monkeypatch.setenv("POLYMIMIC_DATA", str(tmp_path))
    import_shipped()
    assert (tmp_path / "clips" / "w.npz").exists()
    (tmp_path / "dataset.toml").write_text(spec + '[[clip]]\nname = "gone"\nsource = "raw/x.bvh"\n')
    rows = quality.check_shipped()
    assert [r["name"] for r in rows] == ["w", "gone"]
    assert rows[0]["frames"] == 19 and rows[0]["ok"], rows[0]
    assert rows[1]["ok"] is False and "gone.npz" in rows[1]["error"]
    assert [r["name"] for r in quality.check_shipped(["w"])] == ["w"]
    with pytest.raises(UserError, match="not in the dataset spec"):
        quality.check_shipped(["nope"])
