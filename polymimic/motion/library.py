"""All clips packed into torch tensors for fast, batched reference-state queries.

Frames of every clip are concatenated along one axis; ``starts[c]`` is the first frame of clip
``c`` and ``num_frames[c]`` its length. A query ``(clip_id, time)`` clamps the time to
``[0, duration]`` and blends the two neighbouring frames: lerp for positions, velocities and
hinge angles, shortest-path slerp for quaternions (the root quaternion inside ``qpos`` too).
Foot contacts come from the nearest frame. Everything is batched; there is no Python loop over
queries. :meth:`MotionLibrary.now_and_future` is the env's query: now and K control steps ahead.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from polymimic import humanoid
from polymimic import rotations as rot
from polymimic.dataset import resolve_clip
from polymimic.errors import UserError
from polymimic.motion.clip import Clip, load_clip

Tensor = torch.Tensor

_NB = humanoid.NUM_BODIES
# Layout of the packed per-frame vectors (lerped): poses (the root quaternion slot of qpos is
# then overwritten by its slerp) and velocities apart, so that a query of poses alone (the env's
# future frames) reads and blends only those.
_QPOS = slice(0, humanoid.NQ)
_BODY_POS = slice(_QPOS.stop, _QPOS.stop + 3 * _NB)
_POSE_DIM = _BODY_POS.stop
_QVEL = slice(0, humanoid.NV)
_BODY_LIN = slice(_QVEL.stop, _QVEL.stop + 3 * _NB)
_BODY_ANG = slice(_BODY_LIN.stop, _BODY_LIN.stop + 3 * _NB)
_VEL_DIM = _BODY_ANG.stop
# Packed quaternions per frame: 0 = root (qpos[3:7]), 1..24 = body_quat (all slerped).
_NQUAT = 1 + _NB


@dataclass
class MotionState:
    """Reference state; every field has the query's leading shape (e.g. [N] or [N, K]).

    Fields are views into shared per-query buffers (``root_pos`` is ``qpos[..., :3]``, and so
    on): clone a field before changing it in place. A state of poses alone (the future frames
    of :meth:`MotionLibrary.now_and_future`) has ``None`` for the four velocity fields.
    """

    root_pos: Tensor  # (..., 3) world
    root_quat: Tensor  # (..., 4) wxyz
    qpos: Tensor  # (..., 76)
    qvel: Tensor | None  # (..., 75); root angular velocity in the root frame, as MuJoCo
    dof_pos: Tensor  # (..., 69)
    dof_vel: Tensor | None  # (..., 69)
    body_pos: Tensor  # (..., 24, 3) world
    body_quat: Tensor  # (..., 24, 4) world, wxyz
    body_lin_vel: Tensor | None  # (..., 24, 3) world
    body_ang_vel: Tensor | None  # (..., 24, 3) world
    foot_contacts: Tensor  # (..., 4) bool, nearest frame (humanoid.FOOT_BODIES order)

    @classmethod
    def of(cls, qpos, qvel, body_pos, body_quat, body_lin_vel, body_ang_vel, foot_contacts):
        """A state whose root and hinge fields are views of ``qpos`` and ``qvel``."""
        return cls(
            root_pos=qpos[..., :3],
            root_quat=qpos[..., 3:7],
            qpos=qpos,
            qvel=qvel,
            dof_pos=qpos[..., 7:],
            dof_vel=None if qvel is None else qvel[..., 6:],
            body_pos=body_pos,
            body_quat=body_quat,
            body_lin_vel=body_lin_vel,
            body_ang_vel=body_ang_vel,
            foot_contacts=foot_contacts,
        )


def _state_of(pose: Tensor, quat: Tensor, vel: Tensor | None, contacts: Tensor) -> MotionState:
    """The fields of blended frames (any equal leading shape): views of ``pose`` (..., 148),
    ``quat`` (..., 25, 4) and ``vel`` (..., 219; None: a state of poses alone)."""
    return MotionState.of(
        qpos=pose[..., _QPOS],
        qvel=None if vel is None else vel[..., _QVEL],
        body_pos=pose[..., _BODY_POS].unflatten(-1, (_NB, 3)),
        body_quat=quat[..., 1:, :],
        body_lin_vel=None if vel is None else vel[..., _BODY_LIN].unflatten(-1, (_NB, 3)),
        body_ang_vel=None if vel is None else vel[..., _BODY_ANG].unflatten(-1, (_NB, 3)),
        foot_contacts=contacts,
    )


class MotionLibrary:
    """Every clip as concatenated torch tensors on one device.

    Attributes: ``num_clips``, ``clip_names``, ``fps`` [C], ``num_frames`` [C] (long),
    ``starts`` [C] (long, first frame in the packed tensors), ``durations`` [C] = (T - 1) / fps,
    ``weights`` [C] (sampling weights, normalised), ``total_frames``.
    """

    def __init__(
        self,
        clips: Sequence[Clip],
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        weights: Sequence[float] | None = None,
    ):
        clips = list(clips)
        if not clips:
            raise UserError("a motion library needs at least one clip")
        self.device = torch.device(device)
        self.dtype = dtype
        self.clips_meta = [dict(c.meta) for c in clips]
        self.clip_names = [c.name for c in clips]
        self.num_clips = len(clips)
        lengths = np.array([c.num_frames for c in clips], dtype=np.int64)
        if np.any(lengths < 2):
            bad = self.clip_names[int(np.argmin(lengths))]
            raise UserError(f"clip '{bad}' has fewer than 2 frames")
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        fps = np.array([c.fps for c in clips], dtype=np.float64)
        self.total_frames = int(lengths.sum())

        pose = np.zeros((self.total_frames, _POSE_DIM))
        vel = np.zeros((self.total_frames, _VEL_DIM))
        quat = np.zeros((self.total_frames, _NQUAT, 4))
        contacts = np.zeros((self.total_frames, len(humanoid.FOOT_BODIES)), dtype=bool)
        for c, s, n in zip(clips, starts, lengths, strict=True):
            f = slice(int(s), int(s + n))
            pose[f, _QPOS] = c.qpos
            pose[f, _BODY_POS] = c.body_pos.reshape(n, -1)
            vel[f, _QVEL] = c.qvel
            vel[f, _BODY_LIN] = c.body_lin_vel.reshape(n, -1)
            vel[f, _BODY_ANG] = c.body_ang_vel.reshape(n, -1)
            q = np.concatenate([c.qpos[:, None, 3:7], c.body_quat], axis=1)
            quat[f] = rot.continuous_quats(q)  # so slerp between neighbours is the shortest path
            contacts[f] = c.foot_contacts
        # Per frame pair (f, f + 1) and quaternion: the slerp arc phi = theta / pi and
        # 1 / sinc(phi), so a query evaluates only two sinc per quaternion (rot.slerp_weights).
        phi = np.zeros((self.total_frames, _NQUAT))
        phi[:-1] = rot.slerp_phi(quat[:-1], quat[1:])
        phi[starts + lengths - 1] = 0.0  # never blended across clips
        self._phi = torch.as_tensor(phi, dtype=dtype, device=self.device)
        self._inv_sinc = torch.as_tensor(1.0 / np.sinc(phi), dtype=dtype, device=self.device)
        self._pose = torch.as_tensor(pose, dtype=dtype, device=self.device)
        self._vel = torch.as_tensor(vel, dtype=dtype, device=self.device)
        self._quat = torch.as_tensor(quat, dtype=dtype, device=self.device)
        self._contacts = torch.as_tensor(contacts, device=self.device)

        self.starts = torch.as_tensor(starts, device=self.device)
        self.num_frames = torch.as_tensor(lengths, device=self.device)
        self.fps = torch.as_tensor(fps, dtype=dtype, device=self.device)
        self.durations = torch.as_tensor((lengths - 1) / fps, dtype=dtype, device=self.device)
        self._fps64 = torch.as_tensor(fps, dtype=torch.float64, device=self.device)
        self._dur64 = torch.as_tensor((lengths - 1) / fps, dtype=torch.float64, device=self.device)
        self._last_pair = self.num_frames - 2
        if weights is None:
            w = np.ones(self.num_clips)
        else:
            w = np.asarray(weights, dtype=np.float64)
            if w.shape != (self.num_clips,) or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise UserError(f"need {self.num_clips} finite weights >= 0, got {weights}")
            if w.sum() <= 0:
                raise UserError("clip weights sum to zero")
        self.weights = torch.as_tensor(w / w.sum(), dtype=torch.float64, device=self.device)

    # ----------------------------------------------------------------------------------------
    @classmethod
    def from_files(cls, paths: Sequence[str | Path], **kwargs) -> MotionLibrary:
        return cls([load_clip(p) for p in paths], **kwargs)

    @classmethod
    def from_names(cls, names: Sequence[str], **kwargs) -> MotionLibrary:
        """Clip names from the dataset spec (or clip file paths), see dataset.resolve_clip."""

        return cls.from_files([resolve_clip(n) for n in names], **kwargs)

    def clip_index(self, name: str) -> int:
        try:
            return self.clip_names.index(name)
        except ValueError:
            raise UserError(f"clip '{name}' is not in this motion library") from None

    # ----------------------------------------------------------------------------------------
    def state(self, clip_ids: Tensor, times: Tensor) -> MotionState:
        """Reference state of clip ``clip_ids[i]`` at ``times[i]`` s; any equal leading shape."""
        ids = torch.as_tensor(clip_ids, device=self.device).long()
        t = torch.as_tensor(times, device=self.device, dtype=torch.float64)
        shape = ids.shape if ids.shape == t.shape else torch.broadcast_shapes(ids.shape, t.shape)
        ids = ids.expand(shape).reshape(-1)
        t = t.expand(shape).reshape(-1)
        f0, w, near = self._frame_pairs(ids, t)
        pose, quat = self._blend_poses(f0, w)
        vel = self._blend(self._vel, f0, w)
        contacts = self._contacts.index_select(0, near)
        return _state_of(pose.view(*shape, _POSE_DIM), quat.view(*shape, _NQUAT, 4),
                         vel.view(*shape, _VEL_DIM), contacts.view(*shape, -1))  # fmt: skip

    def now_and_future(
        self, clip_ids: Tensor, times: Tensor, num_future: int, dt: float
    ) -> tuple[MotionState, MotionState, Tensor]:
        """Reference states of clips ``clip_ids`` (N,) now and ``num_future`` control steps ahead.

        One batched query at ``times`` (N,) s and at ``times + k * dt``, k = 1..num_future,
        each future time clamped to its clip's end. Returns ``(now, future, time_to)``: ``now``
        [N], the poses alone of ``future`` [N, num_future] (what observations and residual
        targets read; its velocity fields are None), and ``time_to`` (N, num_future) float32,
        the seconds from now to each future frame (k * dt, less near the clip end). Every field
        equals that of :meth:`state` at the same time.
        """
        if num_future < 1:
            raise ValueError(f"num_future must be >= 1, got {num_future}")
        ids = torch.as_tensor(clip_ids, device=self.device).long()
        t = torch.as_tensor(times, device=self.device, dtype=torch.float64)
        n, k1 = len(ids), num_future + 1
        k = torch.arange(1, k1, dtype=torch.float64, device=self.device)
        future_t = torch.minimum(
            t[:, None] + k * float(dt), self._dur64.index_select(0, ids)[:, None]
        )
        all_t = torch.cat([t[:, None], future_t], dim=1)  # (N, K + 1)
        f0, w, near = self._frame_pairs(ids[:, None].expand(n, k1).reshape(-1), all_t.view(-1))
        pose, quat = self._blend_poses(f0, w)
        pose, quat = pose.view(n, k1, _POSE_DIM), quat.view(n, k1, _NQUAT, 4)
        contacts = self._contacts.index_select(0, near).view(n, k1, -1)
        vel_now = self._blend(self._vel, f0.view(n, k1)[:, 0], w.view(n, k1)[:, 0])
        now = _state_of(pose[:, 0], quat[:, 0], vel_now, contacts[:, 0])
        future = _state_of(pose[:, 1:], quat[:, 1:], None, contacts[:, 1:])
        return now, future, (future_t - t[:, None]).float()

    def _frame_pairs(self, ids: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(M,) clip ids and times -> the first frame of each blended pair, its blend weight
        and the nearest frame (foot contacts)."""

        # index math in float64 so frame times land on their frames in long clips too;
        # index_select, not fancy indexing: the same rows, 3x faster on the CPU
        def per_clip(table: Tensor) -> Tensor:
            return table.index_select(0, ids)

        start = per_clip(self.starts)
        t = torch.minimum(t.clamp_min(0.0), per_clip(self._dur64))
        u = t * per_clip(self._fps64)
        i0 = torch.minimum(u.floor().long(), per_clip(self._last_pair))
        w = (u - i0).clamp_(0.0, 1.0).to(self.dtype)
        near = start + torch.minimum(u.round().long(), per_clip(self.num_frames) - 1)
        return start + i0, w, near

    @staticmethod
    def _blend(table: Tensor, f0: Tensor, w: Tensor) -> Tensor:
        """Rows ``f0`` of ``table`` lerped towards rows ``f0 + 1`` by ``w``, (M, D)."""
        return table.index_select(0, f0).lerp_(table.index_select(0, f0 + 1), w[:, None])

    def _blend_poses(self, f0: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        """Blended poses (M, 148) (qpos and body positions) and quaternions (M, 25, 4)."""
        pose = self._blend(self._pose, f0, w)
        # slerp; neighbours were sign-aligned at load, so this is the shortest path
        phi, inv_sinc = self._phi.index_select(0, f0), self._inv_sinc.index_select(0, f0)
        w0, w1 = rot.slerp_weights(phi, inv_sinc, w[:, None])
        quat = self._quat.index_select(0, f0).mul_(w0[..., None])
        quat.addcmul_(self._quat.index_select(0, f0 + 1), w1[..., None])
        pose[:, 3:7] = quat[:, 0]
        return pose, quat

    def sample(
        self, n: int, generator: torch.Generator | None = None, start_prob: float = 0.0
    ) -> tuple[Tensor, Tensor]:
        """n random (clip_ids, times): clips by ``weights``, times uniform in [0, duration).

        A share ``start_prob`` of the samples (each independently) start at t = 0.
        """
        if not 0.0 <= start_prob <= 1.0:
            raise ValueError(f"start_prob must be in [0, 1], got {start_prob}")
        dev = generator.device if generator is not None else self.device
        weights = self.weights.to(dev)
        ids = torch.multinomial(weights, n, replacement=True, generator=generator)
        u = torch.rand(n, generator=generator, device=dev, dtype=torch.float64)
        at_start = torch.rand(n, generator=generator, device=dev) < start_prob
        ids = ids.to(self.device)
        times = u.to(self.device) * self._dur64[ids]
        times = torch.where(at_start.to(self.device), torch.zeros_like(times), times)
        return ids, times.to(self.dtype)
