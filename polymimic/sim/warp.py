"""The GPU backend: N humanoids on MuJoCo Warp (``mujoco_warp``), one world per env.

Built from the same compiled ``MjModel`` as the CPU backend (:func:`polymimic.sim.cpu.build_model`)
and exposing the same interface (:class:`polymimic.sim.base.SimBackend`), with two differences:

* every tensor lives on the backend's ``device`` ("cuda:0", or "cpu" for tests and debugging);
* MuJoCo Warp computes in float32, so ``qpos``/``qvel``/``ctrl`` are float32 (not float64)
  zero-copy views of the warp arrays (``wp.to_torch``). Writes through them reach the sim.

Body tensors are zero-copy views too (body origins, world quaternions wxyz and rotation
matrices); ``body_lin_vel`` is the velocity of each body's *origin*, computed from ``cvel`` as in
the CPU backend (``mj_objectVelocity`` with ``mjOBJ_XBODY``).

One control step is ``substeps`` calls of ``mjw.step`` followed by the position and velocity
stages (kinematics, com_pos, com_vel), so, as on the CPU backend, positions and velocities
describe the state after the last substep. On CUDA that whole sequence, the masked reset and the
forward pass are each captured once into a graph and replayed (one launch per control step);
warp records graphs on its CPU device too, so the tests exercise the same path.

Divergence: MuJoCo Warp has no instability warnings and no automatic reset. After every control
step, envs with a non-finite or huge ``qpos``/``qvel`` (``SimConfig.max_abs_*``) are reported,
counted and reset to the model's default state, as on the CPU backend. Contact or constraint
buffer overflows (``nconmax``/``njmax`` too small) are counted in ``overflow_count`` and logged;
they do not reset envs.

Stream ordering on CUDA: warp launches on its own (blocking) stream, which orders itself with
torch's default stream implicitly. If torch runs on another stream, each call makes warp wait
for it and torch wait for warp (device-side events, no host synchronisation).

Costs measured on the (shared, loaded) 2-core CPU box, warp's CPU device: the first
construction on a machine JIT-compiles the kernels (~45 s; cached afterwards in warp's kernel
cache, ``~/.cache/warp``, and later constructions take 0.2-2 s); a graph-replayed control step
of 4 envs takes ~14 ms, ~5x less than launching the kernels one by one; at 8 envs sim.step is
~6x and TrackingEnv.step ~4x slower than on the cpu backend. CUDA throughput is unmeasured:
``benchmarks/gpu_throughput.py``.
"""

from __future__ import annotations

import gc
import logging
import os
from contextlib import contextmanager

import mujoco
import torch

from polymimic import humanoid
from polymimic.errors import UserError
from polymimic.sim.base import ConfigRates, SimConfig
from polymimic.sim.cpu import _is_round, build_model

log = logging.getLogger(__name__)
Tensor = torch.Tensor


# Per-world buffer sizes. Measured on the CPU backend under random targets up to U(+-pi), with
# humanoids lying on the floor: at most 23 contacts and 96 constraint rows (pyramidal cone,
# condim 3: 4 rows per contact, plus joint limits). MuJoCo Warp's defaults (48 contacts, 64
# rows here) would overflow; these leave 2-3x headroom.
DEFAULT_NCONMAX = 64
DEFAULT_NJMAX = 192

_INSTALL_HINT = 'pip install "mujoco-warp~=4.0.0"'


def _modules():
    """(warp, mujoco_warp), imported on first use so this module imports without them."""
    try:
        import mujoco_warp as mjw
        import warp as wp
    except ImportError as e:
        raise UserError(f"the warp backend needs mujoco-warp ({_INSTALL_HINT}): {e}") from None
    return wp, mjw


def warp_available() -> bool:
    """True when mujoco_warp (and warp) import."""
    try:
        _modules()
    except UserError:
        return False
    return True


def cuda_available() -> bool:
    """True when both warp and torch see a CUDA device."""
    if not warp_available() or not torch.cuda.is_available():
        return False
    wp, _ = _modules()
    return wp.is_cuda_available()


def resolve_device(device: str | None = None) -> str:
    """The warp/torch device string to run on.

    ``None`` or ``"cuda"``: ``cuda:<LOCAL_RANK>`` (torchrun sets it; 0 otherwise), which must
    exist. ``"cuda:K"`` or ``"cpu"`` as given. Raises a UserError that says what is missing.
    """
    wp, _ = _modules()
    if device is None or device == "cuda":
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    device = str(device)
    if device == "cpu":
        return device
    if not device.startswith("cuda:") or not device[5:].isdigit():
        raise UserError(f"warp device must be 'cpu', 'cuda' or 'cuda:K', got '{device}'")
    if not wp.is_cuda_available():
        raise UserError(
            f"warp device '{device}' requested but warp sees no CUDA device (no NVIDIA GPU or "
            "driver here); use the cpu backend, or device='cpu' to run the warp code path on CPU "
            "(slow: for tests)"
        )
    if not torch.cuda.is_available():
        raise UserError(
            f"warp device '{device}' requested but this torch build has no CUDA "
            f"(torch {torch.__version__}); install a CUDA build of torch"
        )
    index = int(device[5:])
    count = min(wp.get_cuda_device_count(), torch.cuda.device_count())
    if index >= count:
        raise UserError(f"warp device '{device}' requested but only {count} CUDA device(s) exist")
    return device


@contextmanager
def _no_gc():
    """Keep the garbage collector from finalising warp objects while a graph is recorded
    (a destructor call recorded into the graph would corrupt it)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


class WarpSim(ConfigRates):
    """``num_envs`` humanoids as the worlds of one MuJoCo Warp ``Data`` on ``device``.

    ``nconmax``/``njmax``: contacts / constraint rows allocated per world. ``graphs``: capture
    and replay graphs (``None``: wherever they are supported: warp's CPU device, and CUDA
    devices with memory pools and conditional graph nodes, driver and toolkit >= 12.4); if a
    capture fails the backend logs it and launches kernels one by one.
    """

    def __init__(
        self,
        num_envs: int,
        config: SimConfig | None = None,
        device: str | None = None,
        *,
        nconmax: int = DEFAULT_NCONMAX,
        njmax: int = DEFAULT_NJMAX,
        graphs: bool | None = None,
    ):
        if isinstance(num_envs, bool) or int(num_envs) != num_envs or num_envs <= 0:
            raise UserError(f"num_envs must be a positive integer, got {num_envs}")
        wp, mjw = _modules()
        self._wp, self._mjw = wp, mjw
        self.config = config or SimConfig()
        self.num_envs = n = int(num_envs)
        self.device = resolve_device(device)
        self.torch_device = torch.device(self.device)
        self.nconmax, self.njmax = int(nconmax), int(njmax)
        self.model = build_model(self.config)  # the CPU backend's model, clamp and checks
        self._wp_device = wp.get_device(self.device)
        with wp.ScopedDevice(self._wp_device):
            self.wp_model = mjw.put_model(self.model)
            self.wp_data = mjw.make_data(
                self.model, nworld=n, nconmax=self.nconmax, njmax=self.njmax
            )
            self._reset_mask_wp = wp.zeros(n, dtype=bool)
        d = self.wp_data
        view = wp.to_torch
        self.qpos = view(d.qpos)  # (N, 76) float32
        self.qvel = view(d.qvel)  # (N, 75)
        self.ctrl = view(d.ctrl)  # (N, 69)
        self._qacc = view(d.qacc)
        self._warmstart = view(d.qacc_warmstart)
        self._time = view(d.time)
        self._overflow = view(d.overflow)
        self._reset_mask = view(self._reset_mask_wp)
        nb = humanoid.NUM_BODIES
        self.body_pos = view(d.xpos)[:, 1 : nb + 1]  # world body 0 dropped
        self.body_quat = view(d.xquat)[:, 1 : nb + 1]  # wxyz, as MuJoCo
        self.body_rotmat = view(d.xmat)[:, 1 : nb + 1]
        cvel = view(d.cvel)[:, 1 : nb + 1]  # (rot, lin) about the root's subtree com
        self.body_ang_vel = cvel[..., :3]
        self._cvel_lin = cvel[..., 3:]
        self._com = view(d.subtree_com)[:, 1]  # the one tree's root: Pelvis
        self.actuator_force = view(d.actuator_force)  # of the last substep, as on the CPU
        self.body_lin_vel = torch.zeros(n, nb, 3, device=self.torch_device)
        self.divergence_count = 0
        self.overflow_count = 0
        self.last_divergence_messages: list[str] = []
        self._graphs: dict[str, object] = {}
        self.graphs = self._graphs_supported() if graphs is None else bool(graphs)
        with self._scope():
            # run every sequence once eagerly: compiles/loads the kernels before any capture
            self._advance()
            self._reset_mask.fill_(True)
            self._reset_kernels()
            self._forward_kernels()
            if self.graphs:
                self._capture()
        self.reset()

    # ---------------------------------------------------------------- properties
    def info(self) -> dict:
        wp, mjw = self._wp, self._mjw
        return {
            "backend": f"mujoco_warp ({self.device})",
            "mujoco": mujoco.__version__,
            "mujoco_warp": getattr(mjw, "__version__", "unknown"),
            "warp": wp.__version__,
            "device": self.device,
            "device_name": self._wp_device.name,
            "num_envs": self.num_envs,
            "precision": "float32",
            "nconmax": self.nconmax,
            "njmax": self.njmax,
            "graphs": self.graphs,
            "integrator": "implicitfast",
            **self.config.to_dict(),
        }

    # ---------------------------------------------------------------- kernels
    def _graphs_supported(self) -> bool:
        wp = self._wp
        if self._wp_device.is_cpu:
            return True
        if not wp.is_mempool_enabled(self._wp_device):
            log.warning("warp: CUDA memory pool disabled on %s; no graph capture", self.device)
            return False
        if not wp.is_conditional_graph_supported():
            log.warning("warp: CUDA driver/toolkit < 12.4 (no conditional graph nodes); "
                        "no graph capture, kernels launched one by one")  # fmt: skip
            return False
        return True

    def _capture(self) -> None:
        wp = self._wp
        try:
            with _no_gc():
                for name, fn in (
                    ("advance", self._advance),
                    ("reset", self._reset_kernels),
                    ("forward", self._forward_kernels),
                ):
                    with wp.ScopedCapture(device=self._wp_device) as cap:
                        fn()
                    self._graphs[name] = cap.graph
        except Exception as e:  # a capture failure costs speed, not correctness
            log.warning("warp: graph capture failed on %s (%s: %s); launching kernels one by "
                        "one", self.device, type(e).__name__, e)  # fmt: skip
            self._graphs.clear()
            self.graphs = False

    def _advance(self) -> None:
        """``substeps`` physics steps, then positions and velocities of the new state."""
        mjw, m, d = self._mjw, self.wp_model, self.wp_data
        for _ in range(self.config.substeps):
            mjw.step(m, d)
        self._forward_kernels()

    def _forward_kernels(self) -> None:
        """Kinematics, subtree coms and body velocities of every world (idempotent)."""
        mjw, m, d = self._mjw, self.wp_model, self.wp_data
        mjw.kinematics(m, d)
        mjw.com_pos(m, d)
        mjw.com_vel(m, d)

    def _reset_kernels(self) -> None:
        """The model's default state in the worlds of ``_reset_mask``, then their kinematics."""
        self._mjw.reset_data(self.wp_model, self.wp_data, reset=self._reset_mask_wp)
        self._forward_kernels()

    def _run(self, name: str, fn) -> None:
        with self._scope():
            graph = self._graphs.get(name)
            if graph is not None:
                self._wp.capture_launch(graph)
            else:
                fn()

    @contextmanager
    def _scope(self):
        """Warp's device (and, on CUDA, ordering with torch's current stream)."""
        wp = self._wp
        with wp.ScopedDevice(self._wp_device):
            if self._wp_device.is_cpu:
                yield
                return
            torch_stream = torch.cuda.current_stream(self.torch_device)
            if torch_stream == torch.cuda.default_stream(self.torch_device):
                yield  # warp's blocking stream orders itself with torch's default stream
                return
            theirs = wp.stream_from_torch(torch_stream)
            ours = wp.get_stream(self._wp_device)
            ours.wait_stream(theirs)
            try:
                yield
            finally:
                theirs.wait_stream(ours)

    # ---------------------------------------------------------------- state io
    def _ids(self, env_ids) -> Tensor:
        return torch.as_tensor(env_ids, dtype=torch.long, device=self.torch_device).reshape(-1)

    def _refresh(self) -> None:
        """Origin velocities: v(p) = v(c) + w x (p - c), c = subtree com of the root."""
        ang, pos = self.body_ang_vel, self.body_pos
        rel = pos - self._com[:, None]
        torch.add(self._cvel_lin, torch.cross(ang, rel, dim=-1), out=self.body_lin_vel)

    def set_state(self, env_ids, qpos: Tensor, qvel: Tensor, forward: bool = True) -> None:
        """Put envs into the given state, as a fresh episode (ctrl holds the pose; warm start,
        time and overflow flags cleared). ``forward=False`` leaves their body tensors stale
        until the next ``step``/``forward``, as on the CPU backend."""
        ids = self._ids(env_ids)
        if ids.numel() == 0:
            return
        f32 = dict(device=self.torch_device, dtype=torch.float32)
        q = torch.as_tensor(qpos).detach().to(**f32)
        self.qpos[ids] = q
        self.qvel[ids] = torch.as_tensor(qvel).detach().to(**f32)
        self.ctrl[ids] = q[:, 7:]  # hold the pose until the next step
        self._warmstart[ids] = 0.0
        self._qacc[ids] = 0.0
        self._time[ids] = 0.0
        self._overflow[ids] = 0
        if forward:
            self.forward(ids)

    def forward(self, env_ids=None) -> None:
        """Recompute kinematics and velocities (of every env: it is one launch either way and
        idempotent for the others)."""
        if env_ids is not None and self._ids(env_ids).numel() == 0:
            return
        self._run("forward", self._forward_kernels)
        self._refresh()

    def reset(self, env_ids=None) -> None:
        """The model's default state (``mjw.reset_data`` by mask) for all or the given envs."""
        if env_ids is None:
            self._reset_mask.fill_(True)
        else:
            ids = self._ids(env_ids)
            if ids.numel() == 0:
                return
            self._reset_mask.fill_(False)
            self._reset_mask[ids] = True
        self._reset_by_mask()

    def _reset_by_mask(self) -> None:
        self._run("reset", self._reset_kernels)
        # reset_data leaves the actuation outputs (NaN after a divergence); mj_resetData zeros
        self.actuator_force.masked_fill_(self._reset_mask[:, None], 0.0)
        self._refresh()

    # ---------------------------------------------------------------- stepping
    def step(self, pd_targets: Tensor) -> Tensor:
        """One control step; returns the (N,) bool diverged mask on ``device``.

        Diverged envs have already been reset to the model's default state; the caller is
        expected to set them to something meaningful (the env resets them to the reference).
        """
        self.ctrl.copy_(pd_targets)
        self._run("advance", self._advance)
        diverged = self._find_diverged()
        overflowed = self._overflow != 0
        any_diverged, any_overflow = torch.stack([diverged.any(), overflowed.any()]).tolist()
        if any_overflow:
            self._note_overflow(overflowed)
        if any_diverged:
            k = int(diverged.sum())
            self.divergence_count += k
            ids = diverged.nonzero().squeeze(-1)
            self.last_divergence_messages = [
                f"env {i}: non-finite or huge qpos/qvel (fp32 MuJoCo Warp)"
                for i in ids[:3].tolist()
            ]
            self._reset_mask.copy_(diverged)
            self._reset_by_mask()
            level = logging.WARNING if _is_round(self.divergence_count, k) else logging.DEBUG
            log.log(level, "%d env(s) diverged this step (%d in total); reset them", k,
                    self.divergence_count)  # fmt: skip
        else:
            self._refresh()
        return diverged

    def _find_diverged(self) -> Tensor:
        """Non-finite or huge state (NaN compares False, so it counts as bad)."""
        cfg = self.config
        bad_qvel = ~(self.qvel.abs().amax(dim=1) <= cfg.max_abs_qvel)
        bad_qpos = ~(self.qpos.abs().amax(dim=1) <= cfg.max_abs_qpos)
        return bad_qvel | bad_qpos

    def _note_overflow(self, overflowed: Tensor) -> None:
        """Contacts or constraint rows beyond the buffers: physics of those worlds is wrong
        for that step (missing contacts/constraints). Counted and logged, flags cleared."""
        k = int(overflowed.sum())
        flags = 0
        for v in self._overflow[overflowed].unique().tolist():
            flags |= int(v)
        self.overflow_count += k
        self._overflow.zero_()
        if _is_round(self.overflow_count, k):
            names = [f.name for f in self._mjw.OverflowType if f.value and flags & f.value]
            log.warning("%d env(s) overflowed MuJoCo Warp buffers (%s; %d in total): raise "
                        "nconmax (%d) / njmax (%d)", k, ",".join(names), self.overflow_count,
                        self.nconmax, self.njmax)  # fmt: skip
