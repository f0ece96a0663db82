"""Per-episode perturbations of the reference and the start state: settings, sampling, math.

A perturbed episode tracks the clip *moved* on the ground and starts from a *disturbed* state:

- reference transform: the whole clip turned by a yaw about the vertical axis through its
  first-frame root xy (so a turned clip starts where it would have started), then shifted by an
  xy offset and lifted by a height offset (a clip whose height is off, as a user's data may be:
  the character starts at the lifted pose and the floor stays where it is). Positions
  ``p -> R p + shift``, rotations ``q -> q_yaw q``, world velocities ``v -> R v``; hinge angles,
  the root's angular velocity (MuJoCo's, in the root frame) and foot contacts are unchanged;
- start state noise: uniform noise on the start's hinge angles and hinge velocities;
- pushes: at random times a horizontal velocity kick of the root (the pelvis), the state
  equivalent of a short external force (as legged_gym's ``push_robots`` does to a base).

Training draws them at every reset from the env's generator (:func:`sample`, magnitudes from
``TrackingEnvConfig.perturb``); the evaluator draws each trial's from its own seed and hands
them to an eval-mode env. Everything at 0 is off, and an env with every perturbation off runs
exactly the code (and draws exactly the random numbers) it ran before they existed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from polymimic import humanoid
from polymimic.configs import Config, param
from polymimic.errors import UserError
from polymimic.motion.library import MotionState

Tensor = torch.Tensor

# the evaluator's (and training's) limits: beyond them a perturbation is no longer "the same
# clip with a real user's errors" (5 cm of height puts a foot 5 cm into or above the floor)
MAX_HEIGHT_OFFSET_M = 0.05
MIN_PUSH_INTERVAL_S = 0.2


@dataclass(frozen=True)
class PerturbationConfig(Config):
    """Magnitudes of the perturbations of an episode; each is uniform in [-value, value]."""

    yaw_deg: float = param(0.0, "deg; yaw of the whole reference (180: any heading)", ge=0, le=180)
    xy_offset_m: float = param(0.0, "m; shift of the reference along x and along y", ge=0, le=10)
    height_offset_m: float = param(
        0.0, "m; lift of the reference and the start state", ge=0, le=MAX_HEIGHT_OFFSET_M
    )
    joint_noise_rad: float = param(0.0, "rad; noise on the start's hinge angles", ge=0, le=0.5)
    joint_vel_noise: float = param(0.0, "rad/s; noise on the start's hinge velocities", ge=0, le=10)
    # pushes need both of these > 0
    push_interval_s: float = param(
        0.0, "s; mean time between pushes, each gap uniform in [0.5, 1.5] x this (0: none)", ge=0
    )
    push_velocity_mps: float = param(
        0.0, "m/s; a push changes the root's horizontal velocity by [0.5, 1] x this", ge=0, le=3
    )

    def check(self) -> None:
        where = type(self).__name__
        if 0 < self.push_interval_s < MIN_PUSH_INTERVAL_S:
            raise UserError(
                f"{where}.push_interval_s: {self.push_interval_s!r} is out of range "
                f"(0 for no pushes, or >= {MIN_PUSH_INTERVAL_S:g} s)"
            )

    @property
    def moves_reference(self) -> bool:
        return self.yaw_deg > 0 or self.xy_offset_m > 0 or self.height_offset_m > 0

    @property
    def noisy_start(self) -> bool:
        return self.joint_noise_rad > 0 or self.joint_vel_noise > 0

    @property
    def pushes(self) -> bool:
        return self.push_interval_s > 0 and self.push_velocity_mps > 0

    @property
    def active(self) -> bool:
        return self.moves_reference or self.noisy_start or self.pushes


@dataclass
class Perturbation:
    """The perturbations of M episodes (rows); see :func:`sample`."""

    yaw: Tensor  # (M,) float64 rad, about z through the clip's first-frame root xy
    offset: Tensor  # (M, 3) float32 m: xy shift and lift of the reference
    joint_noise: Tensor  # (M, 69) float64 rad, added to the start's hinge angles
    joint_vel_noise: Tensor  # (M, 69) float64 rad/s, added to the start's hinge velocities
    push_steps: Tensor | None  # (M, P) long: control step of the episode (1 = its first) ...
    push_vel: Tensor | None  # (M, P, 2) float64 m/s: ... where that push adds this root xy vel
    moves_reference: bool  # whether any row's yaw or offset may be nonzero
    noisy_start: bool  # whether the start state differs from the (transformed) reference

    def _map(self, fn) -> Perturbation:
        """The same perturbation with ``fn`` applied to each of its tensors."""
        names = ("yaw", "offset", "joint_noise", "joint_vel_noise", "push_steps", "push_vel")
        values = {k: getattr(self, k) for k in names}
        return dataclasses.replace(
            self, **{k: None if v is None else fn(v) for k, v in values.items()}
        )

    def rows(self, ids: Tensor) -> Perturbation:
        return self._map(lambda t: t[ids])

    def to(self, device) -> Perturbation:
        return self._map(lambda t: t.to(device))

    @staticmethod
    def cat(parts: list[Perturbation]) -> Perturbation:
        """Rows of several perturbations, in order (the pushes padded to the longest)."""
        with_pushes = [p for p in parts if p.push_steps is not None]
        steps = vel = None
        if with_pushes:
            width = max(p.push_steps.shape[1] for p in with_pushes)
            steps = torch.cat([padded_pushes(p, width)[0] for p in parts])
            vel = torch.cat([padded_pushes(p, width)[1] for p in parts])
        return Perturbation(
            torch.cat([p.yaw for p in parts]), torch.cat([p.offset for p in parts]),
            torch.cat([p.joint_noise for p in parts]),
            torch.cat([p.joint_vel_noise for p in parts]), steps, vel,
            any(p.moves_reference for p in parts), any(p.noisy_start for p in parts),
        )  # fmt: skip


def padded_pushes(p: Perturbation, width: int) -> tuple[Tensor, Tensor]:
    """``p``'s push schedule as ``width`` columns, (M, width) steps (-1: none) and velocities."""
    m = p.yaw.shape[0]
    steps = torch.full((m, width), -1, dtype=torch.long, device=p.yaw.device)  # -1: never
    vel = torch.zeros(m, width, 2, dtype=torch.float64, device=p.yaw.device)
    if p.push_steps is not None:
        k = p.push_steps.shape[1]
        steps[:, :k], vel[:, :k] = p.push_steps, p.push_vel
    return steps, vel


def sample(
    cfg: PerturbationConfig, m: int, generator: torch.Generator, max_steps: int, dt: float
) -> Perturbation:
    """M episodes' perturbations of magnitudes ``cfg`` from ``generator`` (on its device).

    Draw order (fixed, whatever is off): yaw, offsets, hinge angle noise, hinge velocity noise,
    then, with pushes on, the push gaps, directions and sizes. ``max_steps``: the longest
    episode (control steps), which the push schedule covers.
    """
    dev = generator.device

    def signed(*shape) -> Tensor:  # uniform in [-1, 1)
        return torch.rand(*shape, generator=generator, device=dev, dtype=torch.float64) * 2 - 1

    yaw = signed(m) * math.radians(cfg.yaw_deg)
    scale = torch.tensor([cfg.xy_offset_m, cfg.xy_offset_m, cfg.height_offset_m], device=dev)
    offset = (signed(m, 3) * scale.double()).float()
    joint = signed(m, humanoid.NUM_DOF) * cfg.joint_noise_rad
    joint_vel = signed(m, humanoid.NUM_DOF) * cfg.joint_vel_noise
    steps = vel = None
    if cfg.pushes:
        # enough pushes for the longest episode at the shortest gap
        count = math.ceil(max_steps * dt / (0.5 * cfg.push_interval_s)) + 1
        u = torch.rand(m, count, 3, generator=generator, device=dev, dtype=torch.float64)
        times = torch.cumsum((0.5 + u[..., 0]) * cfg.push_interval_s, dim=1)
        steps = torch.round(times / dt).long().clamp_min(1)
        angle = 2 * math.pi * u[..., 1]
        size = (0.5 + 0.5 * u[..., 2]) * cfg.push_velocity_mps
        vel = torch.stack([size * torch.cos(angle), size * torch.sin(angle)], dim=-1)
    return Perturbation(
        yaw, offset, joint, joint_vel, steps, vel, cfg.moves_reference, cfg.noisy_start
    )


def zeros(m: int, device=None) -> Perturbation:
    """M episodes without any perturbation."""
    f64 = dict(dtype=torch.float64, device=device)
    return Perturbation(
        torch.zeros(m, **f64), torch.zeros(m, 3, device=device),
        torch.zeros(m, humanoid.NUM_DOF, **f64), torch.zeros(m, humanoid.NUM_DOF, **f64),
        None, None, False, False,
    )  # fmt: skip


# ---------------------------------------------------------------- the reference transform


@dataclass
class YawShift:
    """Per-env rigid motion of the ground plane: ``p -> Rz(yaw) p + shift``; (N, ...) each."""

    cos: Tensor  # (N,) cos(yaw)
    sin: Tensor  # (N,) sin(yaw)
    cos_half: Tensor  # (N,) cos(yaw / 2): the yaw quaternion (cos_half, 0, 0, sin_half)
    sin_half: Tensor  # (N,)
    shift: Tensor  # (N, 3)

    def rows(self, ids: Tensor) -> YawShift:
        return YawShift(self.cos[ids], self.sin[ids], self.cos_half[ids], self.sin_half[ids],
                        self.shift[ids])  # fmt: skip

    def set_rows(self, ids: Tensor, other: YawShift) -> None:
        for name in ("cos", "sin", "cos_half", "sin_half", "shift"):
            getattr(self, name)[ids] = getattr(other, name)


def yaw_shift(yaw: Tensor, offset: Tensor, pivot_xy: Tensor, dtype=torch.float32) -> YawShift:
    """The transform turning by ``yaw`` (N,) about the vertical axis through ``pivot_xy``
    (N, 2), then shifting by ``offset`` (N, 3): shift = pivot - R pivot + offset."""
    yaw = yaw.double()
    c, s = torch.cos(yaw), torch.sin(yaw)
    px, py = pivot_xy[:, 0].double(), pivot_xy[:, 1].double()
    shift = offset.double().clone()
    shift[:, 0] += px - (c * px - s * py)
    shift[:, 1] += py - (s * px + c * py)
    return YawShift(c.to(dtype), s.to(dtype), torch.cos(yaw / 2).to(dtype),
                    torch.sin(yaw / 2).to(dtype), shift.to(dtype))  # fmt: skip


def _lead(p: Tensor, v: Tensor, trailing: int) -> Tensor:
    """Per-env parameter (N,) shaped to broadcast against ``v`` (N, ..., trailing dims)."""
    return p.reshape(p.shape[0], *([1] * (v.dim() - 1 - trailing)))


def rotate_z(v: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Vectors (N, ..., 3) turned about z by the per-env angle of (N,) ``cos``/``sin``."""
    c, s = _lead(cos, v, 1), _lead(sin, v, 1)
    x, y = v[..., 0], v[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y, v[..., 2]], dim=-1)


def yaw_quat_mul(q: Tensor, cos_half: Tensor, sin_half: Tensor) -> Tensor:
    """q_yaw * q for wxyz quaternions (N, ..., 4), q_yaw = (cos_half, 0, 0, sin_half) per env."""
    c, s = _lead(cos_half, q, 1), _lead(sin_half, q, 1)
    w, x, y, z = q.unbind(-1)
    return torch.stack([c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w], dim=-1)


def transform_state(st: MotionState, t: YawShift) -> MotionState:
    """The reference state ``st`` (leading shape (N,) or (N, K)) moved by ``t`` (a state of
    poses alone stays one)."""
    qpos = st.qpos.clone()
    shift = t.shift.reshape(t.shift.shape[0], *([1] * (st.root_pos.dim() - 2)), 3)
    qpos[..., :3] = rotate_z(st.root_pos, t.cos, t.sin) + shift
    qpos[..., 3:7] = yaw_quat_mul(st.root_quat, t.cos_half, t.sin_half)
    qvel = lin = ang = None
    if st.qvel is not None:
        qvel = st.qvel.clone()
        qvel[..., :3] = rotate_z(st.qvel[..., :3], t.cos, t.sin)  # world; [3:6]: root frame
        lin = rotate_z(st.body_lin_vel, t.cos, t.sin)
        ang = rotate_z(st.body_ang_vel, t.cos, t.sin)
    return MotionState.of(
        qpos=qpos,
        qvel=qvel,
        body_pos=rotate_z(st.body_pos, t.cos, t.sin) + shift[..., None, :],
        body_quat=yaw_quat_mul(st.body_quat, t.cos_half, t.sin_half),
        body_lin_vel=lin,
        body_ang_vel=ang,
        foot_contacts=st.foot_contacts,
    )


def push_velocity(push_steps: Tensor, push_vel: Tensor, episode_step: Tensor) -> Tensor:
    """(N, 2) root xy velocity change of the pushes due at the next control step
    (``episode_step + 1``) of each env."""
    due = push_steps == (episode_step + 1)[:, None]
    return (push_vel * due[..., None]).sum(dim=1)
