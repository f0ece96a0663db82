"""MotionLibrary: packed clips, batched interpolated queries, now and future states, sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from polymimic.errors import UserError
from polymimic.motion.clip import clip_from_qpos, save_clip
from polymimic.motion.library import MotionLibrary, MotionState


@pytest.fixture(scope="module")
def clips(model, synthetic_qpos):
    return [
        clip_from_qpos("a", synthetic_qpos(12, 30.0, 0), 30.0, model=model),
        clip_from_qpos("b", synthetic_qpos(9, 20.0, 1), 20.0, model=model),
        clip_from_qpos("c", synthetic_qpos(15, 50.0, 2), 50.0, model=model),
    ]


@pytest.fixture(scope="module")
def lib64(clips):
    return MotionLibrary(clips, dtype=torch.float64)


def quat_close(a, b, atol):
    """Same rotation: |<a, b>| = 1."""
    dot = torch.abs(torch.sum(torch.as_tensor(a) * torch.as_tensor(b), dim=-1))
    assert torch.allclose(dot, torch.ones_like(dot), atol=atol), float((1 - dot).abs().max())


def frame_fields(clip, i):
    return {
        "qpos": clip.qpos[i],
        "qvel": clip.qvel[i],
        "body_pos": clip.body_pos[i],
        "body_lin_vel": clip.body_lin_vel[i],
        "body_ang_vel": clip.body_ang_vel[i],
    }


def test_attributes(clips, lib64):
    assert lib64.num_clips == 3 and lib64.clip_names == ["a", "b", "c"]
    assert lib64.num_frames.tolist() == [12, 9, 15]
    assert lib64.starts.tolist() == [0, 12, 21]
    assert lib64.total_frames == 36
    np.testing.assert_allclose(lib64.fps.numpy(), [30, 20, 50])
    np.testing.assert_allclose(lib64.durations.numpy(), [11 / 30, 8 / 20, 14 / 50])
    assert MotionLibrary(clips).durations.dtype == torch.float32
    assert lib64.clip_index("b") == 1
    with pytest.raises(UserError, match="not in this motion library"):
        lib64.clip_index("zzz")
    with pytest.raises(UserError):
        MotionLibrary([])


@pytest.mark.parametrize("dtype, atol", [(torch.float64, 1e-9), (torch.float32, 2e-5)])
def test_exact_frame_times_give_stored_frames(clips, dtype, atol):
    lib = MotionLibrary(clips, dtype=dtype)
    ids = torch.cat([torch.full((c.num_frames,), i) for i, c in enumerate(clips)])
    times = torch.cat([torch.arange(c.num_frames, dtype=torch.float64) / c.fps for c in clips])
    s = lib.state(ids, times)
    assert s.qpos.shape == (36, 76) and s.qpos.dtype == dtype
    assert s.body_pos.shape == (36, 24, 3) and s.body_quat.shape == (36, 24, 4)
    assert s.foot_contacts.shape == (36, 4) and s.foot_contacts.dtype == torch.bool

    def stack(name):
        return torch.as_tensor(np.concatenate([getattr(c, name) for c in clips]), dtype=dtype)

    for name in ("qvel", "body_pos", "body_lin_vel", "body_ang_vel"):
        torch.testing.assert_close(getattr(s, name), stack(name), atol=atol, rtol=0)
    qpos = stack("qpos")
    torch.testing.assert_close(s.qpos[:, :3], qpos[:, :3], atol=atol, rtol=0)
    torch.testing.assert_close(s.qpos[:, 7:], qpos[:, 7:], atol=atol, rtol=0)
    quat_close(s.qpos[:, 3:7], qpos[:, 3:7], atol)
    quat_close(s.body_quat, stack("body_quat"), atol)
    assert torch.equal(s.foot_contacts, stack("foot_contacts").bool())
    # the convenience views agree with qpos / qvel
    torch.testing.assert_close(s.root_pos, s.qpos[:, :3])
    torch.testing.assert_close(s.root_quat, s.qpos[:, 3:7])
    torch.testing.assert_close(s.dof_pos, s.qpos[:, 7:])
    torch.testing.assert_close(s.dof_vel, s.qvel[:, 6:])


def test_halfway_interpolation_by_hand(clips, lib64):
    clip = clips[0]
    k = 4
    s = lib64.state(torch.tensor([0]), torch.tensor([(k + 0.5) / clip.fps], dtype=torch.float64))
    for name, a in frame_fields(clip, k).items():
        b = frame_fields(clip, k + 1)[name]
        want = 0.5 * (a + b)
        got = getattr(s, name)[0].numpy()
        if name == "qpos":  # the quaternion part is slerped, not averaged
            got, want = np.delete(got, range(3, 7)), np.delete(want, range(3, 7))
        np.testing.assert_allclose(got, want, atol=1e-12, err_msg=name)
    # slerp at one half = the normalised sum of the two (sign-aligned) quaternions
    for got, q0, q1 in [
        (s.root_quat[0].numpy(), clip.qpos[k, 3:7], clip.qpos[k + 1, 3:7]),
        (s.body_quat[0].numpy(), clip.body_quat[k], clip.body_quat[k + 1]),
    ]:
        q1 = q1 * np.sign(np.sum(q0 * q1, -1, keepdims=True))
        mid = (q0 + q1) / np.linalg.norm(q0 + q1, axis=-1, keepdims=True)
        quat_close(torch.as_tensor(got), torch.as_tensor(mid), 1e-12)


def test_slerp_at_a_third_follows_the_arc(clips, lib64):
    clip = clips[0]
    s = lib64.state(torch.tensor([0]), torch.tensor([(2 + 1 / 3) / clip.fps], dtype=torch.float64))
    r0 = Rotation.from_quat(clip.body_quat[2], scalar_first=True)
    r1 = Rotation.from_quat(clip.body_quat[3], scalar_first=True)
    want = r0 * Rotation.from_rotvec((r0.inv() * r1).as_rotvec() / 3)
    got = Rotation.from_quat(s.body_quat[0].numpy(), scalar_first=True)
    assert (want.inv() * got).magnitude().max() < 1e-9


def test_slerp_takes_shortest_path_across_sign_flip(clips):
    clip = clips[1]
    k = 3
    flipped = type(clip)(**{**clip.__dict__})
    flipped.qpos = clip.qpos.copy()
    flipped.body_quat = clip.body_quat.copy()
    flipped.qpos[k + 1, 3:7] *= -1  # same rotations, opposite hemisphere
    flipped.body_quat[k + 1] *= -1
    ref = MotionLibrary([clip], dtype=torch.float64)
    lib = MotionLibrary([flipped], dtype=torch.float64)
    t = torch.tensor([(k + 0.5) / clip.fps, (k + 0.25) / clip.fps], dtype=torch.float64)
    ids = torch.zeros(2, dtype=torch.long)
    a, b = ref.state(ids, t), lib.state(ids, t)
    quat_close(a.root_quat, b.root_quat, 1e-12)
    quat_close(a.body_quat, b.body_quat, 1e-12)
    # and the interpolated rotation lies between its neighbours (a short arc, not the long one)
    q0 = torch.as_tensor(clip.body_quat[k])
    q1 = torch.as_tensor(clip.body_quat[k + 1])
    gap = torch.abs(torch.sum(q0 * q1, -1))
    assert torch.all(torch.abs(torch.sum(b.body_quat[0] * q0, -1)) >= gap - 1e-12)
    assert torch.all(torch.abs(torch.sum(b.body_quat[0] * q1, -1)) >= gap - 1e-12)
    torch.testing.assert_close(b.body_quat.norm(dim=-1), torch.ones(2, 24, dtype=torch.float64))


def test_times_are_clamped(clips, lib64):
    ids = torch.tensor([0, 0, 1, 2])
    s = lib64.state(ids, torch.tensor([-1.0, 99.0, 0.4000001, 1.0]))
    last = [clips[0].num_frames - 1, clips[1].num_frames - 1, clips[2].num_frames - 1]
    np.testing.assert_allclose(s.body_pos[0].numpy(), clips[0].body_pos[0], atol=1e-12)
    for row, c, i in [(1, 0, last[0]), (2, 1, last[1]), (3, 2, last[2])]:
        np.testing.assert_allclose(s.body_pos[row].numpy(), clips[c].body_pos[i], atol=1e-12)
        np.testing.assert_allclose(s.qvel[row].numpy(), clips[c].qvel[i], atol=1e-12)


def test_leading_shapes_broadcast(lib64):
    ids = torch.tensor([[0, 1], [2, 0]])
    times = torch.tensor([[0.1, 0.2], [0.05, 0.3]])
    s = lib64.state(ids, times)
    assert s.body_pos.shape == (2, 2, 24, 3) and s.qpos.shape == (2, 2, 76)
    flat = lib64.state(ids.reshape(-1), times.reshape(-1))
    torch.testing.assert_close(s.body_quat.reshape(4, 24, 4), flat.body_quat)
    one = lib64.state(torch.tensor(1), torch.tensor(0.1))
    assert one.qpos.shape == (76,)


def test_now_and_future_alignment_and_clamping(clips, lib64):
    ids = torch.tensor([0, 1, 2, 0])
    times = torch.tensor([0.0, 0.13, 0.23, 0.3], dtype=torch.float64)
    dt = 1 / 30
    now, fut, time_to = lib64.now_and_future(ids, times, 3, dt)
    assert isinstance(now, MotionState) and isinstance(fut, MotionState)
    assert now.body_pos.shape == (4, 24, 3) and now.foot_contacts.shape == (4, 4)
    assert fut.body_pos.shape == (4, 3, 24, 3) and fut.foot_contacts.shape == (4, 3, 4)
    assert time_to.shape == (4, 3) and time_to.dtype == torch.float32
    want = lib64.state(ids, times)
    for name in ("qpos", "qvel", "body_pos", "body_quat", "body_ang_vel", "foot_contacts"):
        torch.testing.assert_close(getattr(now, name), getattr(want, name))
    for k in range(1, 4):
        want = lib64.state(ids, times + k * dt)
        torch.testing.assert_close(fut.body_pos[:, k - 1], want.body_pos)
        torch.testing.assert_close(fut.qpos[:, k - 1], want.qpos)
        torch.testing.assert_close(fut.body_quat[:, k - 1], want.body_quat)
    # the future frames are poses alone: no velocities blended
    assert fut.qvel is None and fut.dof_vel is None and fut.body_lin_vel is None
    assert not torch.allclose(fut.body_pos[0, 0], now.body_pos[0])  # k = 1 is t + dt, not t
    # clip 0 is at frame 0 at t = 0 and 30 fps: k = 1 is exactly its next stored frame
    np.testing.assert_allclose(fut.body_pos[0, 0].numpy(), clips[0].body_pos[1], atol=1e-12)
    # clip 2 (duration 0.28 s) queried from 0.23 s: steps 2, 3 pass the end, hold its last frame
    end = clips[2].body_pos[-1]
    np.testing.assert_allclose(fut.body_pos[2, 2].numpy(), end, atol=1e-12)
    np.testing.assert_allclose(fut.body_pos[2, 1].numpy(), end, atol=1e-12)
    assert not np.allclose(fut.body_pos[2, 0].numpy(), end)
    # time to each future frame: k dt, or up to the clip end
    np.testing.assert_allclose(time_to[:2].numpy(), np.tile([dt, 2 * dt, 3 * dt], (2, 1)))
    np.testing.assert_allclose(time_to[2].numpy(), [dt, 0.05, 0.05], rtol=1e-6)  # ends 0.28 s
    np.testing.assert_allclose(time_to[3].numpy(), [dt, 2 * dt, 11 / 30 - 0.3], rtol=1e-6)
    with pytest.raises(ValueError):
        lib64.now_and_future(ids, times, 0, dt)


def test_sampling(clips):
    lib = MotionLibrary(clips)
    g = torch.Generator().manual_seed(0)
    ids, times = lib.sample(20000, generator=g)
    assert ids.shape == times.shape == (20000,) and ids.dtype == torch.long
    assert set(ids.tolist()) == {0, 1, 2}
    counts = torch.bincount(ids, minlength=3).double() / 20000
    assert torch.allclose(counts, torch.full((3,), 1 / 3, dtype=torch.float64), atol=0.02)
    assert torch.all(times >= 0) and torch.all(times < lib.durations[ids])
    assert (times == 0).float().mean() < 0.001
    # reproducible with the same generator seed
    ids2, times2 = lib.sample(20000, generator=torch.Generator().manual_seed(0))
    assert torch.equal(ids, ids2) and torch.equal(times, times2)


@pytest.mark.parametrize("start_prob", [0.0, 0.25, 1.0])
def test_sampling_start_prob(clips, start_prob):
    lib = MotionLibrary(clips)
    _, times = lib.sample(20000, torch.Generator().manual_seed(1), start_prob=start_prob)
    share = float((times == 0).float().mean())
    assert abs(share - start_prob) < 0.015
    with pytest.raises(ValueError):
        lib.sample(3, start_prob=1.5)


def test_sampling_weights(clips):
    lib = MotionLibrary(clips, weights=[0.0, 3.0, 1.0])
    ids, _ = lib.sample(20000, torch.Generator().manual_seed(2))
    counts = torch.bincount(ids, minlength=3).double() / 20000
    assert counts[0] == 0 and abs(float(counts[1]) - 0.75) < 0.02
    with pytest.raises(UserError, match="weights"):
        MotionLibrary(clips, weights=[1.0, -1.0, 1.0])
    with pytest.raises(UserError, match="weights"):
        MotionLibrary(clips, weights=[1.0, 1.0])
    with pytest.raises(UserError, match="sum to zero"):
        MotionLibrary(clips, weights=[0.0, 0.0, 0.0])


def test_from_files_and_names(clips, tmp_path, monkeypatch):
    data = tmp_path / "data"
    paths = [save_clip(c, data / "clips" / f"{c.name}.npz") for c in clips]
    lib = MotionLibrary.from_files(paths, dtype=torch.float64)
    assert lib.clip_names == ["a", "b", "c"]
    np.testing.assert_allclose(lib.state(torch.tensor([2]), torch.tensor([0.0])).body_pos[0],
                               clips[2].body_pos[0], atol=1e-12)  # fmt: skip
    spec = "\n".join(f'[[clip]]\nname = "{c.name}"\nsource = "raw/{c.name}.bvh"\n' for c in clips)
    (data / "dataset.toml").write_text(spec)
    monkeypatch.setenv("POLYMIMIC_DATA", str(data))
    by_name = MotionLibrary.from_names(["c", "a"])
    assert by_name.clip_names == ["c", "a"] and by_name.num_clips == 2
    with pytest.raises(UserError, match="not in the dataset spec"):
        MotionLibrary.from_names(["nope"])
