"""The CPU backend: N humanoids on ``mujoco.batch.Batch``.

State (qpos, qvel, ctrl) is exposed as zero-copy float64 torch views of the batch's state rows;
body kinematics are copied once per call into preallocated float32 tensors. The batch is
*persistent* and every step ends with ``mjSTAGE_VEL``, so positions and velocities describe the
state after the last substep (not the one before it, as plain ``mj_step`` outputs do) and the
next step continues from those stages at no extra cost.

Stability notes (measured on this humanoid, 64 envs x 3 s, targets redrawn every 1/30 s):

==========================  ======================  ================
targets                     clamp 500 N m, 1/120 s  no clamp, 1/120 s
==========================  ======================  ================
U(+-0.17 rad) each step     0 % diverged            0 %
U(+-0.3 rad) each step      98 %                    0 %
U(+-1 rad) each step        100 %                   0 %
fixed U(+-0.3) + N(0, .17)  94 %                    0 %
U(+-pi) each step           100 %                   86 %
==========================  ======================  ================

At 1/240 s the clamped model still diverges on 52 % of envs at U(+-1). The cause: MuJoCo's
position gain is explicit; its damping is implicit (``implicitfast``) only while the force is
not clamped, so a saturated PD on the light hands/wrists/toes integrates as an undamped
bang-bang system. Hence ``SimConfig.torque_limit=None`` (no clamp) by default. Holding a
reference pose is stable either way.

Physics rate (``benchmarks/physics_stability.py``, 64 envs x 3 s from walk's first frame,
targets = that pose + U(+-a) redrawn each control step; share of envs diverged; raw cost per
env per control step on the 2-core machine with nothing else running, 2026-12-15; the
armature is added rotor inertia on every hinge, kg m^2):

====================================  ========  ======  =======  ==============
setting (30 Hz control)               U(+-0.5)  U(+-1)  U(+-pi)  us / env step
====================================  ========  ======  =======  ==============
1/120 s x 4, armature 0.02 (before)   0 %       0 %     100 %    121
1/60 s x 2, armature 0.02             0 %       30 %    100 %    59
1/60 s x 2, 0.02, contact tc 0.04     0 %       34 %    100 %    58
1/60 s x 2, 0.02, implicit            0 %       0 %     16 %     150
1/60 s x 2, armature 0.05             0 %       6 %     100 %    62
1/60 s x 2, armature 0.1              0 %       0 %     100 %    63
1/60 s x 2, armature 0.15 (default)   0 %       0 %     100 %    68
1/90 s x 3, armature 0.02             0 %       0 %     100 %    86
====================================  ========  ======  =======  ==============

With 128 envs x 5 s at U(+-1): armature 0.1 diverges on 4 % of envs from crawl's first frame
(0.07: 23 %), 0.15 and 0.2 on none from walk's or crawl's; hence the default 0.15 (1.78x
cheaper than 1/120 s x 4). At 1/60 s with the MJCF's 0.02 the first divergences are on hips,
knees, shoulders and the torso, and a longer contact time constant does not help; the full
``implicit`` integrator removes them but costs more than 1/120 s x 4. A single hinge under this
PD is stable at 1/60 s (spectral radius 0.83 with the implicit damping), so the instability is
the coupled multi-body dynamics of large target jumps under the explicit position gain; rotor
inertia slows the fastest coupled modes below what the step resolves. PD-holding the T-pose at
1/60 s sinks below 0.9 m in 2 s with 0.02 and stands with 0.15 (tests/test_humanoid.py). A
setting outside the stable ones measured here is warned about when a simulator is built
(``polymimic.sim.base.stability_warning``).
"""

from __future__ import annotations

import logging

import mujoco
import numpy as np
import torch
from mujoco.batch import Batch, SimulationError

from polymimic import humanoid
from polymimic.errors import UserError
from polymimic.sim.base import ConfigRates, SimConfig

log = logging.getLogger(__name__)
Tensor = torch.Tensor

_BAD_WARNINGS = [
    int(mujoco.mjtWarning.mjWARN_BADQPOS),
    int(mujoco.mjtWarning.mjWARN_BADQVEL),
    int(mujoco.mjtWarning.mjWARN_BADQACC),
]
_STAGE_VEL = int(mujoco.mjtStage.mjSTAGE_VEL)
_STAGE_NONE = int(mujoco.mjtStage.mjSTAGE_NONE)


def build_model(config: SimConfig) -> mujoco.MjModel:
    """The humanoid compiled at ``config.timestep`` with the configured armature and clamp."""
    model = humanoid.load_model(timestep=config.timestep)
    model.dof_armature[6:] = config.armature  # the hinges; the free root's 6 dofs have none
    if config.torque_limit is None:
        model.actuator_forcelimited[:] = 0
    else:
        model.actuator_forcelimited[:] = 1
        model.actuator_forcerange[:] = [-config.torque_limit, config.torque_limit]
    check_actuators(model)
    return model


def check_actuators(model: mujoco.MjModel) -> None:
    """Position actuators with unit gear: ctrl is the PD target in radians, kp/kv as tabulated.

    (ProtoMotions' SMPL MJCF has motor gear=500; copied into position actuators that scales
    the target and the gains by 500.)
    """
    gear = model.actuator_gear[:, 0]
    if not np.allclose(gear, 1.0) or np.any(model.actuator_gear[:, 1:] != 0):
        raise RuntimeError(f"actuator gear must be 1, got {np.unique(gear)}")
    if not np.allclose(model.actuator_gainprm[:, 0], humanoid.KP):
        raise RuntimeError("actuator kp differs from the humanoid gain table")
    if not np.allclose(-model.actuator_biasprm[:, 2], humanoid.KD):
        raise RuntimeError("actuator kv differs from the humanoid gain table")


def _as_index(env_ids) -> np.ndarray:
    if isinstance(env_ids, torch.Tensor):
        env_ids = env_ids.detach().cpu().numpy()
    return np.ascontiguousarray(env_ids, dtype=np.int64).reshape(-1)


def _torch_view(arr: np.ndarray) -> Tensor:
    """Zero-copy torch view of a (possibly read-only) bound array."""
    v = arr.view()
    v.flags.writeable = True  # outputs are rewritten by the batch; we only read them
    return torch.from_numpy(v)


class CpuSim(ConfigRates):
    """``num_envs`` humanoids on one persistent ``mujoco.batch.Batch`` (all CPU threads)."""

    def __init__(self, num_envs: int, config: SimConfig | None = None):
        if int(num_envs) != num_envs or num_envs <= 0:
            raise UserError(f"num_envs must be a positive integer, got {num_envs}")
        self.config = config or SimConfig()
        self.num_envs = int(num_envs)
        self.model = build_model(self.config)
        self.batch = Batch(self.model, self.num_envs, nthread=self.config.nthread, persistent=True)
        b = self.batch
        self._qpos_np, self._qvel_np, self._ctrl_np = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl")
        self.qpos = torch.from_numpy(self._qpos_np)
        self.qvel = torch.from_numpy(self._qvel_np)
        self.ctrl = torch.from_numpy(self._ctrl_np)
        self._warmstart_np, self._time_np = b.bind("qacc_warmstart"), b.bind("time")
        nb = humanoid.NUM_BODIES
        # bound outputs, world body 0 dropped; copied out by the batch after each call
        self._xpos = _torch_view(b.bind("xpos"))[:, 1 : nb + 1]
        self._xquat = _torch_view(b.bind("xquat"))[:, 1 : nb + 1]
        self._xmat = _torch_view(b.bind("xmat"))[:, 1 : nb + 1].view(-1, nb, 3, 3)  # live
        self._cvel = _torch_view(b.bind("cvel"))[:, 1 : nb + 1]
        self._com = _torch_view(b.bind("subtree_com"))[:, 1]  # the one tree's root: Pelvis
        self._force = _torch_view(b.bind("actuator_force"))
        n = self.num_envs
        f32 = dict(dtype=torch.float32)
        self.body_pos = torch.zeros(n, nb, 3, **f32)
        self.body_quat = torch.zeros(n, nb, 4, **f32)
        self.body_rotmat = torch.zeros(n, nb, 3, 3, **f32)
        self.body_lin_vel = torch.zeros(n, nb, 3, **f32)
        self.body_ang_vel = torch.zeros(n, nb, 3, **f32)
        self.actuator_force = torch.zeros(n, humanoid.NUM_DOF, **f32)
        self._cvel32 = torch.zeros(n, nb, 6, **f32)
        self._com32 = torch.zeros(n, 3, **f32)
        self.divergence_count = 0
        self.last_divergence_messages: list[str] = []
        self.reset()

    # ---------------------------------------------------------------- properties
    def info(self) -> dict:
        return {
            "backend": "mujoco.batch.Batch (cpu)",
            "mujoco": mujoco.__version__,
            "num_envs": self.num_envs,
            "nthread": self.batch.nthread,
            "integrator": "implicitfast",
            **self.config.to_dict(),
        }

    # ---------------------------------------------------------------- state io
    def _refresh(self, ids: np.ndarray | None = None) -> None:
        """Copy the batch's outputs into the float32 tensors (all envs or the given ones)."""
        if ids is None:
            self.body_pos.copy_(self._xpos)
            self.body_quat.copy_(self._xquat)
            self.body_rotmat.copy_(self._xmat)
            self._cvel32.copy_(self._cvel)
            self._com32.copy_(self._com)
            self.actuator_force.copy_(self._force)
            cvel, com, pos = self._cvel32, self._com32, self.body_pos
            ang, lin_com = cvel[..., :3], cvel[..., 3:]
            self.body_ang_vel.copy_(ang)
            # velocity of the body origin: v(p) = v(c) + w x (p - c), c = subtree com of the root
            torch.add(lin_com, torch.cross(ang, pos - com[:, None], dim=-1), out=self.body_lin_vel)
            return
        t = torch.from_numpy(ids)
        pos = self._xpos[t].float()
        cvel = self._cvel[t].float()
        com = self._com[t].float()
        ang = cvel[..., :3]
        self.body_pos[t] = pos
        self.body_quat[t] = self._xquat[t].float()
        self.body_rotmat[t] = self._xmat[t].float()
        self.body_ang_vel[t] = ang
        self.body_lin_vel[t] = cvel[..., 3:] + torch.cross(ang, pos - com[:, None], dim=-1)
        self.actuator_force[t] = self._force[t].float()

    def set_state(self, env_ids, qpos: Tensor, qvel: Tensor, forward: bool = True) -> None:
        """Put envs into the given state, as a fresh episode.

        Written straight into the state rows (mj_resetData would clear each env's whole 2 MB
        buffer): qpos, qvel, ctrl = the pose's hinge angles, zero warm start, time and
        instability warnings. ``forward=False`` skips recomputing their kinematics: the body
        tensors of those envs then stay stale until the next ``step``/``forward``, which is
        what the env's reset path wants (it observes the reference's kinematics, equal to the
        simulator's by construction of the clips) and saves ~half a physics step per reset.
        """
        ids = _as_index(env_ids)
        if len(ids) == 0:
            return
        qpos_np = torch.as_tensor(qpos).detach().cpu().double().numpy()
        self._qpos_np[ids] = qpos_np
        self._qvel_np[ids] = torch.as_tensor(qvel).detach().cpu().double().numpy()
        self._ctrl_np[ids] = qpos_np[:, 7:]  # hold the pose until the next step
        self._warmstart_np[ids] = 0.0
        self._time_np[ids] = 0.0
        self.batch.warning[ids] = 0
        if forward:
            self.forward(ids)

    def forward(self, env_ids=None) -> None:
        ids = None if env_ids is None else _as_index(env_ids)
        if ids is not None and len(ids) == 0:
            return
        try:
            self.batch.forward(ids, stage=_STAGE_VEL)
        except SimulationError as e:  # a state MuJoCo refuses: fall back to the model default
            self._handle_failed(e.ids)
        self._refresh(ids)

    def reset(self, env_ids=None) -> None:
        ids = None if env_ids is None else _as_index(env_ids)
        if ids is not None and len(ids) == 0:
            return
        self.batch.reset(ids, stage=_STAGE_VEL)
        self._refresh(ids)

    def _handle_failed(self, ids) -> None:
        ids = np.asarray(ids, dtype=np.int64)
        self.last_divergence_messages = [self.batch.error(int(i)) for i in ids[:3]]
        self.batch.reset(ids, stage=_STAGE_VEL)

    # ---------------------------------------------------------------- stepping
    def step(self, pd_targets: Tensor) -> Tensor:
        """One control step (``substeps`` physics steps); returns the (N,) diverged mask.

        Diverged envs have already been reset to the model's default state; the caller is
        expected to set them to something meaningful (the env resets them to the reference).
        """
        self.ctrl.copy_(pd_targets)
        failed = None
        try:
            self.batch.step(nstep=self.config.substeps, stage=_STAGE_VEL)
        except SimulationError as e:  # MuJoCo raised in some envs: they kept their old state
            failed = e.ids
            self.last_divergence_messages = [self.batch.error(int(i)) for i in e.ids[:3]]
        diverged = self._find_diverged()
        if failed is not None:
            diverged[np.asarray(failed, dtype=np.int64)] = True
        if diverged.any():
            ids = np.flatnonzero(diverged)
            self.divergence_count += len(ids)
            self.batch.reset(ids, stage=_STAGE_VEL)
            level = logging.WARNING if _is_round(self.divergence_count, len(ids)) else logging.DEBUG
            log.log(
                level,
                "%d env(s) diverged this step (%d in total); reset them",
                len(ids),
                self.divergence_count,
            )
        self._refresh()
        return torch.from_numpy(diverged)

    def _find_diverged(self) -> np.ndarray:
        """MuJoCo's instability warnings (it auto-resets such envs) or non-finite/huge state."""
        warned = self.batch.warning[:, _BAD_WARNINGS, 1].any(axis=1)
        qpos, qvel = self._qpos_np, self._qvel_np
        with np.errstate(invalid="ignore"):
            bad_qvel = ~(np.abs(qvel).max(axis=1) <= self.config.max_abs_qvel)  # NaN -> bad
            bad_qpos = ~(np.abs(qpos).max(axis=1) <= self.config.max_abs_qpos)
        return warned | bad_qvel | bad_qpos


def _is_round(total: int, added: int) -> bool:
    """True when the running total just crossed 1, 10, 100, ... (to log warnings sparsely)."""
    before = total - added
    k = 1
    while k <= total:
        if before < k <= total:
            return True
        k *= 10
    return False
