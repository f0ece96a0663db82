"""What the tracking environment needs from a physics backend, and the recorded sim settings.

A backend holds ``num_envs`` independent copies of the humanoid. State (qpos, qvel, ctrl) is
exposed as live float64 torch views of the simulator's own arrays; body kinematics are float32
tensors refreshed by every call that moves or recomputes a simulation (``step``, ``forward``,
``set_state``). Body velocities are world-frame velocities of each body's *origin*, the
``mj_objectVelocity`` convention the clip files use too.

Divergence (NaN/inf or huge values, or MuJoCo's own instability warnings) never raises out of
``step``: the backend reports the affected envs, counts them, and the caller puts them back
into a valid state (the env resets them to their reference).
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, fields
from typing import Protocol, runtime_checkable

import torch

from polymimic import humanoid
from polymimic.configs import Config, from_dict, param
from polymimic.errors import UserError

Tensor = torch.Tensor
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimConfig(Config):
    """Physics rate and actuation; stored with every checkpoint (``to_dict``).

    Defaults were chosen by measured stability (see the notes in ``polymimic/sim/cpu.py``):
    physics at 1/60 s with 2 substeps gives 30 Hz control (the paper's rate), stable with a
    rotor inertia (``armature``) of 0.15 kg m^2 on every hinge; without it, large PD-target
    jumps diverge at 1/60 s. Checkpoints trained before this default (1/120 s x 4, armature
    0.02, :data:`LEGACY_SIM`) keep their own settings. ``torque_limit=None`` drops the
    actuators' force clamp: with MuJoCo's explicit position gain, a clamped (saturated) PD loses
    its implicit damping and the light distal bodies (hands, wrists, toes) blow up within a
    second under exploration-like targets at 1/120 s; without the clamp the same targets are
    stable. Set ``torque_limit=humanoid.TORQUE_LIMIT`` (500 N m) to restore the clamp.
    """

    timestep: float = param(humanoid.DEFAULT_TIMESTEP, "s per physics step", gt=0, le=0.05)
    substeps: int = param(2, "physics steps per control step", ge=1)
    armature: float = param(0.15, "kg m^2 rotor inertia added to every hinge", ge=0, le=10)
    torque_limit: float | None = param(None, "N m per hinge; None: unclamped PD", gt=0)
    nthread: int = param(0, "simulation threads (0: all CPUs)", ge=0)
    max_abs_qvel: float = param(1.0e3, "|qvel| above this (rad/s, m/s) is divergence", gt=0)
    max_abs_qpos: float = param(1.0e4, "|qpos| above this (m, rad) is divergence", gt=0)

    @property
    def control_dt(self) -> float:
        return self.timestep * self.substeps

    def same_physics(self, other: SimConfig) -> bool:
        """Whether ``other`` simulates the same dynamics (rate, armature, torque clamp; threads
        aside)."""
        mine, theirs = (self.timestep, self.armature), (other.timestep, other.armature)
        same_clamp = (self.torque_limit is None) == (other.torque_limit is None) and (
            self.torque_limit is None or math.isclose(self.torque_limit, other.torque_limit)
        )
        return (
            self.substeps == other.substeps and same_clamp and all(map(math.isclose, mine, theirs))
        )

    def physics_text(self) -> str:
        clamp = (
            "" if self.torque_limit is None else f", torques clamped at {self.torque_limit:g} N m"
        )
        return f"1/{1 / self.timestep:.0f} s x {self.substeps}, armature {self.armature:g}{clamp}"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["control_dt"] = self.control_dt
        d["control_hz"] = 1.0 / self.control_dt
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SimConfig:
        """Inverse of ``to_dict`` (its derived keys are ignored); unknown keys are an error."""
        return from_dict(cls, {k: v for k, v in d.items() if k not in ("control_dt", "control_hz")})


# The sim settings of every checkpoint trained before 2026-12-15 (physics at 1/120 s x 4, the
# MJCF's armature): the values a checkpoint's config that does not record them ran with.
LEGACY_SIM = {"timestep": 1.0 / 120.0, "substeps": 4, "armature": humanoid.ARMATURE}


def sim_config_of(stored: dict | None, recorded: dict | None = None) -> SimConfig:
    """The SimConfig a checkpoint ran with: its config's ``env.sim`` section, whose missing
    fields (older checkpoints store only the fields that differed from the defaults of their
    day) come from the checkpoint's recorded ``sim`` block and then from :data:`LEGACY_SIM`."""
    stored = dict(stored or {})
    known = {f.name for f in fields(SimConfig)}
    if not stored.keys() >= known:
        recorded = {k: v for k, v in (recorded or {}).items() if k in known and k != "nthread"}
        stored = {**LEGACY_SIM, **recorded, **stored}
    return SimConfig.from_dict(stored)


class ConfigRates:
    """The rate properties both backends derive from their ``config: SimConfig``."""

    config: SimConfig

    @property
    def timestep(self) -> float:
        return self.config.timestep

    @property
    def substeps(self) -> int:
        return self.config.substeps

    @property
    def control_dt(self) -> float:
        return self.config.control_dt


@runtime_checkable
class SimBackend(Protocol):
    """N humanoids stepped together. Shapes: N envs, 24 bodies, 69 actuated hinges."""

    config: SimConfig
    num_envs: int
    divergence_count: int  # envs reported diverged since construction

    qpos: Tensor  # (N, 76) float64, live view of the simulator state
    qvel: Tensor  # (N, 75) float64, live view
    ctrl: Tensor  # (N, 69) float64, live view: PD targets (rad)
    body_pos: Tensor  # (N, 24, 3) float32, world, body origins
    body_quat: Tensor  # (N, 24, 4) float32, world, wxyz
    body_rotmat: Tensor  # (N, 24, 3, 3) float32, world, the same rotations as matrices
    body_lin_vel: Tensor  # (N, 24, 3) float32, world, at the body origin
    body_ang_vel: Tensor  # (N, 24, 3) float32, world
    actuator_force: Tensor  # (N, 69) float32, N m, of the last physics substep

    @property
    def timestep(self) -> float: ...

    @property
    def substeps(self) -> int: ...

    @property
    def control_dt(self) -> float: ...

    def set_state(self, env_ids: Tensor, qpos: Tensor, qvel: Tensor, forward: bool = True) -> None:
        """Start envs afresh from qpos/qvel (ctrl holds the pose, solver history cleared).

        With ``forward`` their body tensors are recomputed; without, they stay stale until
        the next ``step``/``forward``."""
        ...

    def step(self, pd_targets: Tensor) -> Tensor:
        """Write PD targets (N, 69) and advance one control step; returns a bool (N,) mask of
        envs that diverged (their state is invalid until the caller sets it)."""
        ...

    def reset(self, env_ids: Tensor | None = None) -> None:
        """Reset envs to the model's default state (clears warnings and solver history)."""
        ...

    def forward(self, env_ids: Tensor | None = None) -> None:
        """Recompute kinematics and velocities of envs from their current state."""
        ...

    def info(self) -> dict:
        """JSON-able description (backend, versions, SimConfig) for checkpoints."""
        ...


BACKENDS = ("cpu", "warp")


# Share of envs diverged under PD targets = a clip's first pose + U(+-1 rad) redrawn every
# control step (64-128 envs x 3-5 s, walk and crawl; benchmarks/physics_stability.py, the
# table in polymimic/sim/cpu.py): (timestep, armature) -> rate, at 30 Hz control, implicitfast.
MEASURED_DIVERGENCE = {
    (1 / 120, 0.02): 0.0,
    (1 / 90, 0.02): 0.0,
    (1 / 60, 0.02): 0.30,
    (1 / 60, 0.05): 0.06,
    (1 / 60, 0.07): 0.23,
    (1 / 60, 0.10): 0.04,
    (1 / 60, 0.15): 0.0,
    (1 / 60, 0.20): 0.0,
}


def stability_warning(config: SimConfig) -> str | None:
    """Why ``config`` may diverge on this humanoid (None: measured stable, or finer than a
    setting measured stable). A smaller timestep and a larger armature are taken to be at least
    as stable as a measured stable setting."""
    dt, arm = config.timestep, config.armature
    rate = MEASURED_DIVERGENCE.get(next(
        (k for k in MEASURED_DIVERGENCE if math.isclose(k[0], dt) and math.isclose(k[1], arm)),
        None,
    ))  # fmt: skip
    if rate == 0.0 or any(
        r == 0.0 and dt <= t * (1 + 1e-9) and arm >= a - 1e-12
        for (t, a), r in MEASURED_DIVERGENCE.items()
    ):
        return None
    where = f"timestep {dt:.4g} s, armature {arm:g}"
    if rate is not None:
        return (
            f"physics at {where} diverged on {100 * rate:.0f} % of envs under random PD targets "
            "(U(+-1 rad), benchmarks/physics_stability.py); training may lose envs to it"
        )
    return (
        f"physics at {where} is not known to be stable for this humanoid (no setting measured "
        "stable has a timestep as large and an armature as small; see polymimic/sim/cpu.py): "
        "check it with benchmarks/physics_stability.py"
    )


def make_sim(
    num_envs: int,
    config: SimConfig | None = None,
    backend: str = "cpu",
    device: str | None = None,
    **kwargs,
):
    """A physics backend by name: ``"cpu"`` (mujoco.batch, float64) or ``"warp"`` (MuJoCo
    Warp, float32, on ``device``: default ``cuda:<LOCAL_RANK>``). ``kwargs`` go to WarpSim.
    A setting not known to be stable is warned about (:func:`stability_warning`)."""
    note = stability_warning(config or SimConfig())
    if note:
        log.warning(note)
    if backend == "cpu":
        if device not in (None, "cpu"):
            raise UserError(f"the cpu backend runs on device 'cpu', got '{device}'")
        if kwargs:
            raise UserError(f"the cpu backend takes no options {sorted(kwargs)}")
        from polymimic.sim.cpu import CpuSim

        return CpuSim(num_envs, config)
    if backend == "warp":
        from polymimic.sim.warp import WarpSim  # imports warp only when asked for

        return WarpSim(num_envs, config, device=device, **kwargs)
    raise UserError(f"unknown sim backend '{backend}' (choose from {', '.join(BACKENDS)})")
