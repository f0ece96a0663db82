"""Tracking reward: pure batched torch functions (ProtoMotions v2 ``global_tracking`` recipe).

Each tracking term is ``r_k = exp(c_k * e_k)`` with the error averaged *before* the exp:

=====  ======  =====  ==========================================================
term   weight  c      error e_k
=====  ======  =====  ==========================================================
gp     0.5     -100   mean over bodies of mean over xyz of (p_ref - p_sim)^2
gr     0.3     -10    mean over bodies of angle(q_ref q_sim^-1)^2  (rad^2)
rh     0.2     -100   (z_root_sim - z_root_ref)^2
jv     0.1     -0.5   mean over bodies of mean over xyz of (v_ref - v_sim)^2
jav    0.1     -0.1   mean over bodies of mean over xyz of (w_ref - w_sim)^2
=====  ======  =====  ==========================================================

plus ``energy = -sum_dof |tau * qdot|`` with weight 1e-5, zeroed during the reset grace period.
"Mean over xyz" divides the squared distance by 3, as ProtoMotions does. Positions are world
positions with spawn offsets already removed (the env does that in one place).
Total reward = sum_k w_k r_k.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from polymimic.configs import Config, param
from polymimic.rotations import quat_angle_between

Tensor = torch.Tensor

TERMS = ("gp", "gr", "rh", "jv", "jav", "energy")


@dataclass(frozen=True)
class RewardConfig(Config):
    """Weights ``w_k`` (>= 0) and error scales ``c_k`` (< 0) of the terms above."""

    w_gp: float = param(0.5, "weight of the global body-position term", ge=0)
    c_gp: float = param(-100.0, "scale of the position error (1/m^2)", lt=0)
    w_gr: float = param(0.3, "weight of the global body-rotation term", ge=0)
    c_gr: float = param(-10.0, "scale of the rotation error (1/rad^2)", lt=0)
    w_rh: float = param(0.2, "weight of the root-height term", ge=0)
    c_rh: float = param(-100.0, "scale of the root-height error (1/m^2)", lt=0)
    w_jv: float = param(0.1, "weight of the body linear-velocity term", ge=0)
    c_jv: float = param(-0.5, "scale of the velocity error (s^2/m^2)", lt=0)
    w_jav: float = param(0.1, "weight of the body angular-velocity term", ge=0)
    c_jav: float = param(-0.1, "scale of the angular-velocity error (s^2/rad^2)", lt=0)
    w_energy: float = param(1.0e-5, "weight of the energy penalty (per W)", ge=0)

    def weights(self) -> dict[str, float]:
        return {t: getattr(self, f"w_{t}") for t in TERMS}

    def to_dict(self) -> dict:
        return asdict(self)


def mean_sq_error(a: Tensor, b: Tensor) -> Tensor:
    """Mean over bodies and xyz of the squared difference: (N, B, 3) -> (N,)."""
    return (a - b).square().mean(dim=(-2, -1))


def reward_terms(
    sim_body_pos: Tensor,
    sim_body_quat: Tensor,
    sim_body_lin_vel: Tensor,
    sim_body_ang_vel: Tensor,
    ref_body_pos: Tensor,
    ref_body_quat: Tensor,
    ref_body_lin_vel: Tensor,
    ref_body_ang_vel: Tensor,
    power: Tensor,
    in_grace: Tensor,
    cfg: RewardConfig = RewardConfig(),
) -> dict[str, Tensor]:
    """Unweighted terms, each (N,). Body tensors (N, 24, 3|4); root = body 0.

    power: (N,) sum over dofs of |tau * qdot| (W); in_grace: (N,) bool.
    """
    gp = torch.exp(cfg.c_gp * mean_sq_error(sim_body_pos, ref_body_pos))
    ang = quat_angle_between(sim_body_quat, ref_body_quat)
    gr = torch.exp(cfg.c_gr * ang.square().mean(-1))
    dz = sim_body_pos[:, 0, 2] - ref_body_pos[:, 0, 2]
    rh = torch.exp(cfg.c_rh * dz.square())
    jv = torch.exp(cfg.c_jv * mean_sq_error(sim_body_lin_vel, ref_body_lin_vel))
    jav = torch.exp(cfg.c_jav * mean_sq_error(sim_body_ang_vel, ref_body_ang_vel))
    energy = torch.where(in_grace, torch.zeros_like(power), -power)
    return {"gp": gp, "gr": gr, "rh": rh, "jv": jv, "jav": jav, "energy": energy}


def total_reward(terms: dict[str, Tensor], cfg: RewardConfig = RewardConfig()) -> Tensor:
    """sum_k w_k r_k, (N,)."""
    w = cfg.weights()
    out = w["gp"] * terms["gp"]
    for t in TERMS[1:]:
        out = out + w[t] * terms[t]
    return out


def actuator_power(actuator_force: Tensor, dof_vel: Tensor) -> Tensor:
    """sum over dofs of |tau * qdot|, (N,)."""
    return (actuator_force * dof_vel).abs().sum(-1)
