"""The left-right mirror of a policy: it sees the mirror of each observation and returns the
mirror of the actor's action, so it tracks a mirrored clip (:mod:`polymimic.motion.mirror`) as
the actor tracks the clip, without training. A mirrored expert teaches a mirrored clip."""

from __future__ import annotations

import torch
from torch import nn

from polymimic.env.observations import mirror_obs_map
from polymimic.motion.mirror import HINGE_SIGN, HINGE_SOURCE
from polymimic.policy.networks import Actor


class MirroredActor(nn.Module):
    """``actor`` (observations of ``num_future`` target frames) acting on mirrored states; the
    same ``act`` as an Actor. Both maps are signed permutations, so the mirror is exact up to
    the skeleton's small asymmetry in the physics."""

    def __init__(self, actor: Actor, num_future: int):
        super().__init__()
        self.actor, self.act_dim, self.obs_dim = actor, actor.act_dim, actor.obs_dim
        index, sign = mirror_obs_map(num_future)
        if len(index) != actor.obs_dim:
            raise ValueError(
                f"{num_future} future frames give {len(index)} obs, not {actor.obs_dim}"
            )
        self.register_buffer("obs_index", index)
        self.register_buffer("obs_sign", sign)
        self.register_buffer("act_index", torch.as_tensor(HINGE_SOURCE))
        self.register_buffer("act_sign", torch.as_tensor(HINGE_SIGN, dtype=torch.float32))

    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sign = self.obs_sign.to(obs.dtype)
        mean, std = self.actor.act(sign * obs.index_select(-1, self.obs_index))
        act_sign = self.act_sign.to(mean.dtype)
        return act_sign * mean.index_select(-1, self.act_index), std.index_select(
            -1, self.act_index
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.act(obs)[0]
