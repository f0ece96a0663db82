"""Ship a policy as one ONNX file (observation normaliser included) plus a metadata JSON.

``export_onnx(checkpoint, out_dir)`` writes

- ``<stem>.onnx``: input ``obs`` float32 (batch, obs_dim) raw, *unnormalised* observations as
  :class:`polymimic.env.tracking.TrackingEnv` builds them; output ``action`` float32
  (batch, act_dim), the policy's mean action. The running-mean/variance normaliser (frozen,
  clamped to +-5) is part of the graph, so nothing else is needed to run the policy;
- ``<stem>.onnx.json``: everything a runtime needs to build observations and apply actions:
  the observation layout (names and slices, K future frames), obs_dim, act_dim, the control
  dt, physics timestep and substeps, the joint order (``humanoid.JOINT_NAMES``), the PD gains
  kp/kd per joint, the action mode and how actions map to PD targets, and the clips.

``check_onnx(onnx_path, checkpoint, steps=100)`` drives the MuJoCo humanoid with actions from
onnxruntime alone (observations from our env) and compares every step's actions with the
torch policy's; they must agree to 1e-5 (max abs difference).
"""

from __future__ import annotations

import json
import logging
import math
import os
import warnings
from pathlib import Path

import numpy as np
import torch

from polymimic import humanoid
from polymimic.errors import UserError
from polymimic.policy.loader import load_policy
from polymimic.utils import atomic_write

FORMAT = "polymimic-onnx/1"
_UMASK = os.umask(0o022)
os.umask(_UMASK)
OPSET = 18
TOLERANCE = 1e-5
# the metadata's env settings and check_onnx's env: the physics the policy runs on anywhere
BACKEND = "cpu"


class MeanAction(torch.nn.Module):
    """obs -> the actor's mean action (normaliser included); what the ONNX graph computes."""

    def __init__(self, actor: torch.nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor.act(obs)[0]


def metadata_path(onnx_path: str | Path) -> Path:
    p = Path(onnx_path)
    return p.with_name(p.name + ".json")


def _pd_rule(env_cfg) -> dict:
    clip = env_cfg.action_clip
    if env_cfg.action_mode == "absolute":
        formula = f"pd_target = {env_cfg.action_scale!r} * clip(action, -{clip!r}, {clip!r})"
    else:
        formula = (
            f"pd_target = ref_dof_pos(t + control_dt) + {env_cfg.residual_scale!r} * "
            f"clip(action, -{clip!r}, {clip!r})"
        )
    return {
        "mode": env_cfg.action_mode,
        "scale": env_cfg.action_scale if env_cfg.action_mode == "absolute" else None,
        "residual_scale": env_cfg.residual_scale if env_cfg.action_mode == "residual" else None,
        "clip": clip,
        "pd_target": formula,
        "ref_dof_pos": "the reference clip's 69 hinge angles (qpos[7:]) one control step ahead"
        if env_cfg.action_mode == "residual"
        else None,
        "units": "PD targets in radians, one per joint in joint_names order",
        "torque": "tau = kp * (pd_target - q) - kd * qdot per hinge (MuJoCo position actuator, "
        "held for every physics substep of the control step)",
    }


def build_metadata(policy, onnx_name: str) -> dict:
    """The JSON-able description written beside the ONNX file."""
    env_cfg = policy.env_config()
    sim = env_cfg.sim
    layout = policy.data["obs_layout"]
    obs_dim = int(layout["obs_dim"])
    act_dim = int(policy.actor.act_dim)
    p = policy.policy_config
    return {
        "format": FORMAT,
        "onnx": onnx_name,
        "opset": OPSET,
        "inputs": {"obs": {"dtype": "float32", "shape": ["batch", obs_dim]}},
        "outputs": {"action": {"dtype": "float32", "shape": ["batch", act_dim]}},
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "num_future": int(layout.get("num_future", env_cfg.num_future)),
        "obs_layout": layout,
        "normalizer": "included in the graph: (obs - mean) / sqrt(var + eps), clamped to "
        f"+-{policy.actor.normalizer.clip:g}",
        "control_dt": sim.control_dt,
        "control_hz": 1.0 / sim.control_dt,
        "physics_timestep": sim.timestep,
        "substeps": sim.substeps,
        "integrator": "implicitfast",
        "torque_limit": sim.torque_limit,
        "joint_names": list(humanoid.JOINT_NAMES),
        "body_names": list(humanoid.BODY_NAMES),
        "kp": [float(x) for x in humanoid.KP],
        "kd": [float(x) for x in humanoid.KD],
        "armature": sim.armature,
        "qpos_layout": "root pos xyz (m), root quat wxyz, 69 hinge angles (joint_names order)",
        "action": _pd_rule(env_cfg),
        "clips": policy.clips,
        "policy": {
            "kind": policy.kind,
            "actor_hidden": list(p.actor_hidden),
            "activation": p.activation,
            "action_std": p.action_std,
            "output": "the Gaussian policy's mean (its fixed std is not exported)",
        },
        "source_checkpoint": {
            "path": policy.path,
            "iteration": int(policy.data.get("iteration", 0)),
            "samples": int(policy.data.get("samples", 0)),
            "humanoid": policy.data.get("humanoid", ""),
        },
        "sim_recorded": policy.data.get("sim", {}),
        "env_config": env_cfg.to_dict(),
    }


def _quiet_export(module, example, path: str) -> None:
    """torch.onnx.export (the torch.export-based exporter) without its chatter."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "onnxscript")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                module,
                (example,),
                None,
                input_names=["obs"],
                output_names=["action"],
                dynamic_shapes={"obs": {0: torch.export.Dim("batch")}},
                dynamo=True,
                opset_version=OPSET,
                verbose=False,
                optimize=True,
            )
        program.save(path)
        os.chmod(path, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; exports are for sharing
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def export_onnx(checkpoint, out_dir: str | Path | None = None) -> dict:
    """Write ``<stem>.onnx`` and ``<stem>.onnx.json`` for a checkpoint into ``out_dir``.

    checkpoint: a path or a loaded :class:`polymimic.policy.loader.Policy`; out_dir defaults
    to the checkpoint's folder. Returns {"onnx", "metadata", "obs_dim", "act_dim", "bytes"}.
    """
    policy = load_policy(checkpoint, backend=BACKEND)
    stem = Path(policy.path).stem if policy.path else "policy"
    out = Path(out_dir) if out_dir is not None else Path(policy.path or ".").parent
    onnx_path = out / f"{stem}.onnx"
    meta = build_metadata(policy, onnx_path.name)
    module = MeanAction(policy.actor).eval()
    example = torch.zeros(2, meta["obs_dim"])
    atomic_write(onnx_path, lambda tmp: _quiet_export(module, example, tmp))
    text = json.dumps(meta, indent=2)

    def write_json(tmp):
        Path(tmp).write_text(text)
        os.chmod(tmp, 0o666 & ~_UMASK)

    atomic_write(metadata_path(onnx_path), write_json)
    return {
        "onnx": str(onnx_path),
        "metadata": str(metadata_path(onnx_path)),
        "obs_dim": meta["obs_dim"],
        "act_dim": meta["act_dim"],
        "bytes": onnx_path.stat().st_size,
    }


def onnx_session(onnx_path: str | Path, threads: int = 1):
    """An onnxruntime CPU session for an exported policy (UserError if it cannot load)."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise UserError("check_onnx needs onnxruntime: pip install onnxruntime") from None
    path = Path(onnx_path)
    if not path.is_file():
        raise UserError(f"{path}: no such ONNX file")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise UserError(f"{path}: onnxruntime cannot load it ({type(e).__name__}: {e})") from None


@torch.inference_mode()
def check_onnx(onnx_path, checkpoint, steps: int = 100, clip=None, tol: float = TOLERANCE) -> dict:
    """Drive the humanoid ``steps`` control steps with onnxruntime's actions; compare with torch.

    The env (one, eval mode, the policy's settings) runs on ``clip`` (default: the checkpoint's
    first clip) and restarts it at its end. At every step the ONNX action drives the simulator
    and the torch actor's mean action on the same observation is compared with it.
    Returns {"steps", "max_abs_diff", "mean_abs_diff", "tolerance", "passed", "clip",
    "gt_err_mean", "diverged_steps", "metadata_ok"}; ``passed`` needs max_abs_diff <= tol and
    finite actions at every step.
    """
    if int(steps) != steps or steps < 1:
        raise UserError(f"steps must be a positive integer, got {steps}")
    policy = load_policy(checkpoint, backend=BACKEND)
    sess = onnx_session(onnx_path)
    (inp,), (outp,) = sess.get_inputs(), sess.get_outputs()
    obs_dim = int(policy.data["obs_layout"]["obs_dim"])
    if inp.shape[-1] != obs_dim or outp.shape[-1] != policy.actor.act_dim:
        raise UserError(
            f"{onnx_path}: ONNX shapes {inp.shape} -> {outp.shape} do not fit the checkpoint "
            f"(obs_dim {obs_dim}, act_dim {policy.actor.act_dim})"
        )
    meta_file = metadata_path(onnx_path)
    metadata_ok = None
    if meta_file.is_file():
        meta = json.loads(meta_file.read_text())
        metadata_ok = (
            meta.get("obs_dim") == obs_dim
            and meta.get("act_dim") == policy.actor.act_dim
            and meta.get("obs_layout") == policy.data["obs_layout"]
            and meta.get("joint_names") == list(humanoid.JOINT_NAMES)
        )
    env = policy.make_env([clip if clip is not None else policy.clips[0]])
    obs = env.reset()
    diffs, errs = [], []
    abs_sum, count, diverged = 0.0, 0, 0
    for _ in range(int(steps)):
        x = obs.detach().to(torch.float32).numpy()
        a_onnx = sess.run([outp.name], {inp.name: x})[0]
        if not np.isfinite(a_onnx).all():
            diffs.append(math.inf)
            break
        diff = np.abs(a_onnx - policy.actor.act(obs)[0].numpy())
        diffs.append(float(diff.max()))
        abs_sum, count = abs_sum + float(diff.sum()), count + diff.size
        obs, _, _, _, info = env.step(torch.from_numpy(np.ascontiguousarray(a_onnx)))
        errs.append(float(info["gt_err"][0]))
        diverged += int(info["diverged"][0])
    d = np.asarray(diffs)
    return {
        "steps": len(errs),
        "clip": env.library.clip_names[0],
        "max_abs_diff": float(d.max()),
        "mean_abs_diff": abs_sum / max(count, 1),
        "tolerance": tol,
        "passed": bool(d.max() <= tol and len(errs) == int(steps)),
        "gt_err_mean": float(np.nanmean(errs)) if errs else math.nan,
        "diverged_steps": diverged,
        "metadata_ok": metadata_ok,
        "onnx": str(onnx_path),
    }
