"""The batched motion-tracking environment: N humanoids imitating clips of a MotionLibrary.

One control step (30 Hz by default):

1. actions (N, 69) -> PD targets (``action_mode``), written to the simulator, physics stepped;
2. time advances by dt; the reference is queried once for now and the K future frames;
3. reward terms, tracking errors, early termination and clip-end truncation;
4. observations (heading frame); envs that ended are reset (RSI) and their observation rows
   replaced; the pre-reset observations are returned as ``info["final_obs"]`` for bootstrapping.

Spawn offsets: each env's character lives at ``reference + spawn_offset`` (xy respawn shift and
terrain height in z). The offset is added in exactly one place, :meth:`TrackingEnv._spawn`,
and removed in exactly one place, :meth:`TrackingEnv._sim_bodies`, which every reward,
observation and metric reads. On flat ground the offsets change nothing physically.

Reference perturbations (:mod:`polymimic.env.perturb`): each env may track its clip turned by a
yaw about the vertical axis through the clip's first-frame root xy, shifted in xy and lifted;
the transformed reference is what every observation, reward and metric sees, and the start
state is taken from it. The transform is applied in exactly one place,
:meth:`TrackingEnv._moved`, to every reference state the env queries. Training draws the
perturbations (and start-state noise and pushes) at every reset from ``config.perturb``; an
eval-mode env takes each env's from :meth:`TrackingEnv.set_trials` (the evaluator's seeded
trials) and ignores ``config.perturb``. With none of them, the env runs as it did without them.

No Python loop over envs anywhere in the step path.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, fields

import torch

from polymimic import humanoid
from polymimic.configs import Config, from_dict, param, to_dict
from polymimic.env import metrics as M
from polymimic.env import observations as O
from polymimic.env import perturb as P
from polymimic.env import rewards as R
from polymimic.env import starts as S
from polymimic.env import terminations as T
from polymimic.errors import UserError
from polymimic.motion.library import MotionState
from polymimic.rotations import quat_to_matrix
from polymimic.sim.base import BACKENDS, SimConfig, make_sim

Tensor = torch.Tensor

ACTION_MODES = ("absolute", "residual")
DRIVES = ("policy", "reference")


@dataclass
class TrackingEnvConfig(Config):
    """Every environment default lives here; ``sim`` and ``reward`` are nested sections."""

    num_future: int = param(2, "K future target frames in the observation (PM2: 2)", ge=0, le=100)
    # "absolute": PD target = action_scale * clip(a, -1, 1), as PM2 (pi * a, offset 0 for SMPL's
    #   +-180 deg limits, sampled actions clamped); not PM3's pi * tanh(a): the policy bounds
    #   its own mean (tanh or a bounds loss) and the env only clamps.
    # "residual": PD target = reference dof_pos at t + dt + residual_scale * clip(a, -1, 1)
    action_mode: str = param("absolute", "PD target rule", choices=ACTION_MODES)
    action_scale: float = param(math.pi, "rad per unit action, absolute mode", gt=0)
    residual_scale: float = param(0.5, "rad per unit action, residual mode", gt=0)
    action_clip: float = param(1.0, "actions are clamped to [-action_clip, action_clip]", gt=0)
    early_termination: bool = param(True, "end an episode when the error passes the threshold")
    termination_threshold: float = param(0.25, "m, max per-body error (PM2 flat ground)", gt=0)
    grace_steps: int = param(5, "steps after a reset without termination or energy term", ge=0)
    start_prob: float = param(0.2, "share of resets at t = 0 (the rest uniform)", ge=0, le=1)
    drive: str = param("policy", "'reference': state set from the clip (checks)", choices=DRIVES)
    spawn_spacing: float = param(0.0, "m; > 0 spreads envs on an xy grid", ge=0)
    spawn_jitter: float = param(0.0, "m; uniform random xy offset at every reset", ge=0)
    seed: int = param(0, "random seed of resets (a training run sets it from its own seed)")
    # One thread is faster here: the kernels are small, and a second thread that the OS or the
    # simulator's pool preempts stalls every parallel region (2-10x slower on a busy box).
    torch_threads: int = param(1, "torch threads for the env's tensor work (0: as is)", ge=0)
    backend: str = param(
        "cpu", "physics: mujoco.batch (cpu, float64) or MuJoCo Warp", choices=BACKENDS
    )
    device: str | None = param(None, "warp only: 'cpu' or 'cuda:K' (default cuda:<LOCAL_RANK>)")
    sim: SimConfig = param(factory=SimConfig)
    reward: R.RewardConfig = param(factory=R.RewardConfig)
    # drawn at every training reset; eval mode ignores it (the evaluator sets each trial's)
    perturb: P.PerturbationConfig = param(factory=P.PerturbationConfig)
    # where training episodes start: uniform in the clip, or where the policy fails
    adaptive_starts: S.AdaptiveStartConfig = param(factory=S.AdaptiveStartConfig)

    @property
    def action_rule(self) -> tuple[str, float]:
        """What an action means: the PD target rule and its radians per unit action. Two
        policies whose rules differ cannot label, warm-start or anchor each other."""
        scale = self.residual_scale if self.action_mode == "residual" else self.action_scale
        return self.action_mode, scale

    def action_text(self) -> str:
        mode, scale = self.action_rule
        return f"{mode} PD targets at {scale:g} rad per unit action"

    def to_dict(self) -> dict:
        return to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrackingEnvConfig:
        return from_dict(cls, d)


@dataclass
class BodyState:
    """World-frame body state with spawn offsets removed; (N, 24, 3|4) each."""

    pos: Tensor
    quat: Tensor
    rotmat: Tensor
    lin_vel: Tensor
    ang_vel: Tensor

    def rows(self, ids: Tensor) -> BodyState:
        return BodyState(*(getattr(self, f.name)[ids] for f in fields(self)))


class TrackingEnv:
    """N humanoids tracking clips of ``library``; torch tensors in, torch tensors out.

    ``eval_mode``: no early termination, every env starts its clip at t = 0 (or at control
    step ``eval_start_steps[i]``, see :meth:`set_trials`), and env i always tracks clip
    ``eval_clip_ids[i]`` (default i mod num_clips). Clip ends still truncate and auto-reset (to
    the same start of the same clip, with the same perturbation).
    """

    act_dim = humanoid.NUM_DOF

    def __init__(
        self,
        library,
        num_envs: int,
        config: TrackingEnvConfig | None = None,
        eval_mode: bool = False,
        eval_clip_ids: Tensor | None = None,
        sim=None,
    ):
        if isinstance(num_envs, bool) or int(num_envs) != num_envs or num_envs <= 0:
            raise UserError(f"num_envs must be a positive integer, got {num_envs}")
        self.config = config if config is not None else TrackingEnvConfig()
        if isinstance(self.config, dict):
            self.config = TrackingEnvConfig.from_dict(self.config)
        cfg = self.config
        self.library = library
        self.num_envs = n = int(num_envs)
        self.eval_mode = bool(eval_mode)
        if sim is None:
            sim = make_sim(n, cfg.sim, backend=cfg.backend, device=cfg.device)
        if sim.num_envs != n:
            raise ValueError(f"sim has {sim.num_envs} envs, env wants {n}")
        self.sim = sim
        self.dt = float(sim.control_dt)
        self.num_future = int(cfg.num_future)
        self._num_query = max(self.num_future, 1)  # residual actions need the next frame
        self.obs_dim = O.obs_dim(self.num_future)
        self.obs_layout = O.obs_layout(self.num_future)
        # every tensor of the env lives on the simulator's device (cpu, or cuda:K for warp)
        self.device = dev = getattr(sim, "torch_device", None) or torch.device("cpu")
        lib_dev = getattr(library, "device", None)
        if lib_dev is not None and torch.device(lib_dev) != dev:
            raise UserError(
                f"motion library is on {lib_dev} but the simulator on {dev}; build the library "
                f"with device='{dev}'"
            )
        if dev.type == "cpu":
            self.generator = torch.Generator().manual_seed(int(cfg.seed))
        else:
            self.generator = torch.Generator(device=dev).manual_seed(int(cfg.seed))

        if eval_clip_ids is None:
            eval_clip_ids = torch.arange(n) % library.num_clips
        eval_clip_ids = torch.as_tensor(eval_clip_ids, dtype=torch.long).reshape(-1).to(dev)
        if eval_clip_ids.shape != (n,):
            raise UserError(f"eval_clip_ids needs {n} entries, got {tuple(eval_clip_ids.shape)}")
        if eval_clip_ids.min() < 0 or eval_clip_ids.max() >= library.num_clips:
            raise UserError(f"eval_clip_ids must be in [0, {library.num_clips}), got out of range")
        self.eval_clip_ids = eval_clip_ids

        self.clip_ids = torch.zeros(n, dtype=torch.long, device=dev)
        self.times = torch.zeros(n, dtype=torch.float64, device=dev)
        self.episode_step = torch.zeros(n, dtype=torch.long, device=dev)
        self.spawn_offset = torch.zeros(n, 3, device=dev)
        # clip durations in float64 (frame counts and fps are exact) so clip ends land on frames
        if hasattr(library, "num_frames"):
            frames = torch.as_tensor(library.num_frames).to(dev, torch.float64)
            self._durations = (frames - 1) / torch.as_tensor(library.fps).to(dev, torch.float64)
        else:
            self._durations = torch.as_tensor(library.durations).to(dev, torch.float64)
        self._grid = self._grid_offsets(n, cfg.spawn_spacing).to(dev)
        self._next_ref_dof_pos = torch.zeros(n, humanoid.NUM_DOF, device=dev)
        self._all = torch.arange(n, device=dev)
        # perturbations (polymimic.env.perturb), allocated when first used
        self.eval_start_steps = torch.zeros(n, dtype=torch.long, device=dev)
        self._trial_perturbation: P.Perturbation | None = None
        self._ref_transform: P.YawShift | None = None  # None: the library's reference as it is
        self._clip_origin_xy: Tensor | None = None
        self._push_steps: Tensor | None = None  # (N, P) long, episode step of each push
        self._push_vel: Tensor | None = None  # (N, P, 2)
        # an upper bound of any episode's control steps (what a push schedule covers)
        self._max_episode_steps = math.ceil(float(self._durations.max()) / self.dt)
        # failure-weighted reset starts (training only); None: the library's uniform draw
        self.start_sampler: S.FailureStarts | None = None
        if cfg.adaptive_starts.enabled and not self.eval_mode:
            weights = getattr(library, "weights", torch.ones(library.num_clips))
            self.start_sampler = S.FailureStarts(self._durations, weights, cfg.adaptive_starts)
        self.obs: Tensor | None = None
        self._stale = False

    # ---------------------------------------------------------------- public
    @property
    def sim_info(self) -> dict:
        """Sim rate and actuation plus the action mapping; JSON-able, for checkpoints."""
        cfg = self.config
        return {
            **self.sim.info(),
            "action_mode": cfg.action_mode,
            "action_scale": cfg.action_scale if cfg.action_mode == "absolute" else None,
            "residual_scale": cfg.residual_scale if cfg.action_mode == "residual" else None,
            "action_clip": cfg.action_clip,
        }

    def set_trials(self, start_steps=None, perturbation: P.Perturbation | None = None) -> None:
        """Eval mode: env i starts its clip at control step ``start_steps[i]`` (default 0) with
        row i of ``perturbation`` (None: none), from the next reset on (and at every auto-reset)."""
        if not self.eval_mode:
            raise ValueError("set_trials is for an eval-mode env (training draws its own)")
        n, dev = self.num_envs, self.device
        steps = torch.zeros(n, dtype=torch.long) if start_steps is None else start_steps
        steps = torch.as_tensor(steps).reshape(-1).to(dev, torch.long)
        if steps.shape != (n,):
            raise UserError(f"start_steps needs {n} entries, got {tuple(steps.shape)}")
        ends = T.clip_ended(steps * self.dt, self._durations[self.eval_clip_ids], self.dt)
        if (steps < 0).any() or ends.any():
            raise UserError("start_steps must be >= 0 and leave at least one step of the clip")
        if perturbation is not None and perturbation.yaw.shape != (n,):
            raise UserError(f"perturbation needs {n} rows, got {tuple(perturbation.yaw.shape)}")
        self.eval_start_steps = steps
        self._trial_perturbation = None if perturbation is None else perturbation.to(dev)
        self._ref_transform = self._push_steps = self._push_vel = None
        self.obs = None  # the next step resets first

    def reference_state(self) -> MotionState:
        """(N,) the reference of every env now, as the env sees it (perturbations applied)."""
        return self._moved(self.library.state(self.clip_ids, self.times))

    def reset(self, seed: int | None = None) -> Tensor:
        """Reset every env (RSI, or clip starts in eval mode); returns observations (N, D)."""
        with torch_threads(self.config.torch_threads):
            if seed is not None:
                self.generator.manual_seed(int(seed))
            self.obs = torch.zeros(self.num_envs, self.obs_dim, device=self.device)
            self._reset_envs(self._all, self.obs)
        return self.obs

    def step(self, actions) -> tuple[Tensor, Tensor, Tensor, Tensor, dict]:
        """Advance one control step: ``(obs, reward, terminated, truncated, info)``.

        actions: (N, 69) float, finite. obs (N, obs_dim) float32 (the new episode's first
        observation for envs that ended), reward (N,) float32, terminated/truncated (N,) bool.
        terminated: tracking failure or simulator divergence (do not bootstrap); truncated: the
        clip ended (bootstrap from ``info["final_obs"]``). Ended envs are reset before return.

        info: ``reward_terms`` {gp, gr, rh, jv, jav, energy, total}: floats, unweighted means
        over envs (total is the weighted reward's mean); ``gt_err``, ``max_body_err`` (N,) m of
        this step (inf where diverged); ``diverged`` (N,) bool; ``final_obs`` (N, obs_dim), the
        observation before any reset (rows of diverged envs zeroed); ``clip_ids``, ``times``,
        ``episode_step`` (N,) of the step just taken (before resets); ``divergence_count`` int.
        """
        with torch_threads(self.config.torch_threads):
            return self._step(actions)

    def _step(self, actions):
        if self.obs is None:
            self.reset()
        cfg = self.config
        a = self._check_actions(actions)
        if cfg.drive == "policy":
            if self._push_steps is not None:
                self._push()
            diverged = self.sim.step(self._pd_targets(a))
        else:
            diverged = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        self.times += self.dt
        self.episode_step += 1
        ref, future, time_to = self._query(self.clip_ids, self.times)
        if cfg.drive == "reference":
            self._spawn(self._all, ref.qpos, ref.qvel)
        self._stale = False  # step (or the reference drive's forward) refreshed every env
        sim = self._sim_bodies()

        in_grace = self.episode_step <= cfg.grace_steps
        power = R.actuator_power(self.sim.actuator_force, self.sim.qvel[:, 6:].float())
        terms = R.reward_terms(
            sim.pos, sim.quat, sim.lin_vel, sim.ang_vel,
            ref.body_pos, ref.body_quat, ref.body_lin_vel, ref.body_ang_vel,
            power, in_grace, cfg.reward,
        )  # fmt: skip
        reward = R.total_reward(terms, cfg.reward)
        errs = T.body_pos_errors(sim.pos, ref.body_pos)
        gt = errs.mean(-1)  # = metrics.gt_err, from the errors computed once
        max_err = errs.amax(-1)

        failed = torch.zeros_like(diverged)
        if cfg.early_termination and not self.eval_mode:
            failed = T.tracking_failed(max_err, self.episode_step, cfg.termination_threshold,
                                       cfg.grace_steps)  # fmt: skip
        terminated = failed | diverged
        truncated = T.clip_ended(self.times, self._durations[self.clip_ids], self.dt) & ~terminated
        if self.start_sampler is not None:
            self.start_sampler.record(self.clip_ids, self.times, terminated)

        obs = self._observe(sim, future, time_to)
        if diverged.any():  # keep garbage out of the learner: zero obs and reward
            obs[diverged] = 0.0
            reward = torch.where(diverged, torch.zeros_like(reward), reward)
            for v in terms.values():
                v[diverged] = 0.0
            # tracking was lost: report an infinite error (a failed clip for the evaluator)
            gt = torch.where(diverged, torch.full_like(gt, math.inf), gt)
            max_err = torch.where(diverged, torch.full_like(max_err, math.inf), max_err)

        # the per-term means and the total in one host transfer (one sync on a GPU)
        names = [*terms, "total"]
        means = torch.stack([*(v.mean().double() for v in terms.values()), reward.mean().double()])
        info = {
            "reward_terms": dict(zip(names, means.tolist(), strict=True)),
            "gt_err": gt,
            "max_body_err": max_err,
            "diverged": diverged,
            "clip_ids": self.clip_ids.clone(),
            "times": self.times.clone(),
            "episode_step": self.episode_step.clone(),
            "divergence_count": int(self.sim.divergence_count),
        }
        done = terminated | truncated
        info["final_obs"] = obs
        if done.any():
            obs = obs.clone()
            self._reset_envs(done.nonzero().squeeze(-1), obs)
        self.obs = obs
        return obs, reward, terminated, truncated, info

    def sync_kinematics(self) -> None:
        """Recompute the simulator's body tensors of envs reset since the last step.

        (Resets skip that forward pass for speed; ``step`` does not need it.)"""
        if self._stale:
            self.sim.forward()
            self._stale = False

    def gt_err(self) -> Tensor:
        """(N,) gt_err of the simulator now against the reference now (offsets removed)."""
        self.sync_kinematics()
        return M.gt_err(self._sim_bodies().pos, self.reference_state().body_pos)

    # ---------------------------------------------------------------- spawn offsets
    def _spawn(self, ids: Tensor, qpos: Tensor, qvel: Tensor, forward: bool = True) -> None:
        """THE one place where spawn offsets are applied: reference state -> simulator."""
        qpos = qpos.to(torch.float64).clone()
        qpos[:, :3] += self.spawn_offset[ids].to(torch.float64)
        self.sim.set_state(ids, qpos, qvel, forward=forward)

    def _sim_bodies(self) -> BodyState:
        """THE one place where spawn offsets are removed: simulator -> reference frame."""
        s = self.sim
        return BodyState(s.body_pos - self.spawn_offset[:, None], s.body_quat, s.body_rotmat,
                         s.body_lin_vel, s.body_ang_vel)  # fmt: skip

    # ---------------------------------------------------------------- reference perturbations
    def _moved(self, state: MotionState, ids: Tensor | None = None) -> MotionState:
        """THE one place where the reference transform is applied: the library's reference
        state of all envs (or of envs ``ids``) -> the reference those envs track."""
        if self._ref_transform is None:
            return state
        t = self._ref_transform if ids is None else self._ref_transform.rows(ids)
        return P.transform_state(state, t)

    def _query(self, clips: Tensor, times: Tensor, ids: Tensor | None = None):
        """(now, future, time_to) of the references of all envs (or of ``ids``) at ``times``."""
        ref, future, time_to = self.library.now_and_future(clips, times, self._num_query, self.dt)
        return self._moved(ref, ids), self._moved(future, ids), time_to

    def _set_perturbation(self, ids: Tensor, clips: Tensor, p: P.Perturbation) -> None:
        """Envs ``ids`` (tracking ``clips``) take their rows of ``p``: transform and pushes."""
        n, dev = self.num_envs, self.device
        if p.moves_reference and self._ref_transform is None:
            none = P.zeros(n, dev)
            pivot = torch.zeros(n, 2, device=dev)
            self._ref_transform = P.yaw_shift(none.yaw, none.offset, pivot, self._ref_dtype)
        if self._ref_transform is not None:
            if self._clip_origin_xy is None:  # the yaw's pivot: each clip's first root xy
                every = torch.arange(self.library.num_clips, device=dev)
                first = self.library.state(every, torch.zeros(len(every), device=dev))
                self._clip_origin_xy = first.root_pos[:, :2].clone()
            t = P.yaw_shift(p.yaw, p.offset, self._clip_origin_xy[clips], self._ref_dtype)
            self._ref_transform.set_rows(ids, t)
        if p.push_steps is not None:
            if self._push_steps is None:
                self._push_steps, self._push_vel = P.padded_pushes(
                    P.zeros(n, dev), p.push_steps.shape[1]
                )
            self._push_steps[ids] = p.push_steps
            self._push_vel[ids] = p.push_vel

    @property
    def _ref_dtype(self) -> torch.dtype:
        return getattr(self.library, "dtype", torch.float32)

    def _push(self) -> None:
        """The pushes due at this step: a kick of each pushed root's horizontal velocity."""
        dv = P.push_velocity(self._push_steps, self._push_vel, self.episode_step)
        self.sim.qvel[:, :2] += dv.to(self.sim.qvel.dtype)

    @staticmethod
    def _grid_offsets(n: int, spacing: float) -> Tensor:
        out = torch.zeros(n, 3)
        if spacing > 0:
            cols = math.ceil(math.sqrt(n))
            i = torch.arange(n)
            out[:, 0] = (i % cols).float() * spacing
            out[:, 1] = (i // cols).float() * spacing
        return out

    # ---------------------------------------------------------------- internals
    def _check_actions(self, actions) -> Tensor:
        a = torch.as_tensor(actions)
        shape = (self.num_envs, self.act_dim)
        if tuple(a.shape) != shape:
            raise ValueError(f"actions must have shape {shape}, got {tuple(a.shape)}")
        if not a.is_floating_point():
            raise ValueError(f"actions must be floating point, got {a.dtype}")
        a = a.detach().to(self.device, torch.float32)
        if not torch.isfinite(a).all():
            bad = (~torch.isfinite(a)).any(-1).nonzero().squeeze(-1)[:8].tolist()
            raise ValueError(f"actions hold NaN or inf (envs {bad}...)")
        return a

    def _pd_targets(self, a: Tensor) -> Tensor:
        cfg = self.config
        a = a.clamp(-cfg.action_clip, cfg.action_clip)
        if cfg.action_mode == "absolute":
            return a * cfg.action_scale
        return self._next_ref_dof_pos + cfg.residual_scale * a

    def _observe(self, bodies: BodyState, future, time_to: Tensor, ids: Tensor | None = None):
        """Observations of all envs, or of envs ``ids`` (``bodies``/``future`` restricted)."""
        pos, rotmat, lin, ang = bodies.pos, bodies.rotmat, bodies.lin_vel, bodies.ang_vel
        k = self.num_future
        if k > 0:
            obs = O.tracking_obs(pos, rotmat, lin, ang, future.body_pos[:, :k],
                                 future.body_quat[:, :k], time_to[:, :k])  # fmt: skip
        else:
            obs = O.self_obs(pos, rotmat, lin, ang)
        if ids is None:
            self._next_ref_dof_pos = future.dof_pos[:, 0].clone()
        else:
            self._next_ref_dof_pos[ids] = future.dof_pos[:, 0]
        return obs

    def _reset_envs(self, ids: Tensor, obs_out: Tensor) -> None:
        """Reference state initialisation of envs ``ids``; writes their rows of ``obs_out``."""
        cfg = self.config
        m = len(ids)
        if m == 0:
            return
        pert = None
        if self.eval_mode:
            clips = self.eval_clip_ids[ids]
            times = self.eval_start_steps[ids].to(torch.float64) * self.dt  # 0: the clip start
            if self._trial_perturbation is not None:
                pert = self._trial_perturbation.rows(ids)
        else:
            sampler = self.start_sampler or self.library
            clips, times = sampler.sample(m, generator=self.generator, start_prob=cfg.start_prob)
            times = times.to(torch.float64)
        offset = self._grid[ids].clone()
        if cfg.spawn_jitter > 0:
            jitter = torch.rand(m, 2, generator=self.generator, device=self.device)
            offset[:, :2] += (jitter * 2 - 1) * cfg.spawn_jitter
        if not self.eval_mode and cfg.perturb.active:
            pert = P.sample(cfg.perturb, m, self.generator, self._max_episode_steps, self.dt)
        self.spawn_offset[ids] = offset
        self.clip_ids[ids] = clips
        self.times[ids] = times
        self.episode_step[ids] = 0
        if pert is not None:
            self._set_perturbation(ids, clips, pert)
        ref, future, time_to = self._query(clips, times, ids)
        qpos, qvel = ref.qpos, ref.qvel
        noisy = pert is not None and pert.noisy_start
        if noisy:
            qpos, qvel = qpos.double().clone(), qvel.double().clone()
            qpos[:, 7:] += pert.joint_noise
            qvel[:, 6:] += pert.joint_vel_noise
        self._spawn(ids, qpos, qvel, forward=noisy)
        if noisy:  # a state off the reference: observe the simulator's kinematics
            bodies = self._sim_bodies().rows(ids)
        else:
            self._stale = True
            # The simulator's kinematics of a state set from the reference equal the reference's
            # (clips are made by our model's FK), so observe the reference and skip a forward.
            bodies = BodyState(ref.body_pos, ref.body_quat, quat_to_matrix(ref.body_quat),
                               ref.body_lin_vel, ref.body_ang_vel)  # fmt: skip
        obs_out[ids] = self._observe(bodies, future, time_to, ids)


@contextmanager
def torch_threads(n: int):
    """Run the block with ``n`` torch threads (0: as they are)."""
    old = torch.get_num_threads()
    if n <= 0 or n == old:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)
