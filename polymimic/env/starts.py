"""Failure-weighted training starts: reset where the policy falls, not uniformly in the clip.

Reference state initialisation draws a clip by its weight and a start time uniform in it. A
policy that tracks most of a clip and falls in one hard second (a cartwheel's hand plant, a
leap's landing) then spends most of its samples where it already succeeds. The idea, from
BeyondMimic's adaptive sampling (Liao et al. 2025, Sec. III-F), is to cut every clip into time
bins, keep a decaying count of the failures (early terminations) per bin, and start more
episodes a little *before* the bins that fail, mixed with the uniform draw so that nothing is
forgotten.

Our form of it (:class:`FailureStarts`):

- per (clip, bin): ``visits`` = env steps spent there and ``fails`` = episodes that terminated
  there, both decaying by ``exp(-1 / memory_steps)`` per env step; ``rate = fails / visits`` is a
  per-step failure hazard, so a bin is not favoured only because many episodes pass it;
- a bin's weight is its own rate plus the next ``lookahead_bins`` bins' rates, the k-th later one
  times ``lookahead ** k``: starting a little ahead of a failure is what teaches its approach;
- start probabilities: ``uniform_share`` x the uniform draw (clip weights, time uniform) plus the
  rest in proportion to the weights, over every bin of every clip, so a clip that fails more is
  also drawn more; with no failure recorded yet it is the uniform draw;
- the time is uniform inside the drawn bin, and a share ``start_prob`` still starts at t = 0.

Training envs only; the evaluator's trials never use it. The counts travel in the trainers'
checkpoints (``state_dict``), so a resumed run draws its starts as the interrupted one did.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from polymimic.configs import Config, param

Tensor = torch.Tensor


@dataclass
class AdaptiveStartConfig(Config):
    """Failure-weighted reset starts (:mod:`polymimic.env.starts`)."""

    enabled: bool = param(False, "draw training starts where the policy fails (else uniform)")
    bin_s: float = param(0.5, "s; width of the time bins a clip is cut into", gt=0, le=60)
    uniform_share: float = param(0.2, "share of starts drawn uniformly, as without it", ge=0, le=1)
    lookahead: float = param(0.8, "weight of the k-th later bin's failures: this**k", ge=0, le=1)
    lookahead_bins: int = param(2, "later bins whose failures draw starts ahead", ge=0, le=50)
    memory_steps: float = param(1000.0, "env steps over which the counts decay by 1/e", gt=0)


def bin_weights(rate: Tensor, valid: Tensor, lookahead: float, lookahead_bins: int) -> Tensor:
    """(C, B) start weight of every bin: ``sum_k lookahead**k * rate[:, b + k]``, k = 0..K,
    over the clip's own bins only (zero outside ``valid``)."""
    rate = torch.where(valid, rate, torch.zeros_like(rate))
    w = rate.clone()
    for k in range(1, lookahead_bins + 1):
        if k >= rate.shape[1]:
            break
        w[:, :-k] += lookahead**k * rate[:, k:]
    return torch.where(valid, w, torch.zeros_like(w))


class FailureStarts:
    """Start sampler of a training env: :meth:`record` every step, :meth:`sample` at resets.

    ``durations`` (C,) s and ``clip_weights`` (C,) as the motion library's; same ``sample``
    signature as :meth:`polymimic.motion.library.MotionLibrary.sample`, times in float64.
    """

    def __init__(self, durations: Tensor, clip_weights: Tensor, cfg: AdaptiveStartConfig):
        self.cfg = cfg
        dev = durations.device
        dur = durations.to(torch.float64)
        self.num_bins = (dur / cfg.bin_s).ceil().clamp_min(1).long()  # (C,)
        c, b = len(dur), int(self.num_bins.max())
        self.shape = (c, b)
        starts = torch.arange(b, device=dev, dtype=torch.float64) * cfg.bin_s
        self.valid = torch.arange(b, device=dev)[None] < self.num_bins[:, None]
        bin_len = (dur[:, None] - starts[None]).clamp(0, cfg.bin_s)
        self.bin_start, self.bin_len = starts, torch.where(self.valid, bin_len, 0.0)
        # the draw without it: a clip by its weight, then a time uniform in the clip
        w = clip_weights.to(dev, torch.float64)
        frac = self.bin_len / dur.clamp_min(1e-12)[:, None]
        frac = torch.where(dur[:, None] > 0, frac, (starts[None] == 0).to(frac))  # 1-frame clips
        self.uniform = (w / w.sum())[:, None] * frac
        self.visits = torch.zeros(c * b, dtype=torch.float64, device=dev)
        self.fails = torch.zeros(c * b, dtype=torch.float64, device=dev)
        self._decay = math.exp(-1.0 / cfg.memory_steps)

    def bins(self, clip_ids: Tensor, times: Tensor) -> Tensor:
        """Flat (clip, bin) index of each (clip, time); times past the end fall in the last bin."""
        b = (times.to(torch.float64) / self.cfg.bin_s).floor().long()
        b = torch.minimum(b.clamp_min(0), self.num_bins[clip_ids] - 1)
        return clip_ids * self.shape[1] + b

    def record(self, clip_ids: Tensor, times: Tensor, failed: Tensor) -> None:
        """One env step: every env visited its (clip, bin); ``failed`` ones terminated there."""
        idx = self.bins(clip_ids, times)
        self.visits.mul_(self._decay).index_add_(0, idx, torch.ones_like(idx, dtype=torch.float64))
        self.fails.mul_(self._decay)
        if failed.any():
            f = idx[failed]
            self.fails.index_add_(0, f, torch.ones_like(f, dtype=torch.float64))

    def failure_rate(self) -> Tensor:
        """(C, B) decayed failures per env step in each bin (0 where never visited)."""
        rate = self.fails / self.visits.clamp_min(1e-12)
        return torch.where(self.visits > 0, rate, 0.0).view(self.shape)

    def probabilities(self) -> Tensor:
        """(C, B) start probability of every bin (sums to 1)."""
        cfg = self.cfg
        w = bin_weights(self.failure_rate(), self.valid, cfg.lookahead, cfg.lookahead_bins)
        total = w.sum()
        if not total > 0 or cfg.uniform_share >= 1:
            return self.uniform
        return cfg.uniform_share * self.uniform + (1 - cfg.uniform_share) * w / total

    def clip_shares(self) -> Tensor:
        """(C,) share of starts that go to each clip now."""
        return self.probabilities().sum(1)

    def shift_from_uniform(self) -> float:
        """Total-variation distance of the start draw from the uniform one: 0 = uniform, at most
        ``1 - uniform_share`` (every adaptive start in one bin)."""
        return 0.5 * float((self.probabilities() - self.uniform).abs().sum())

    def state_dict(self) -> dict:
        return {"visits": self.visits.cpu(), "fails": self.fails.cpu()}

    def load_state_dict(self, state: dict) -> None:
        """Counts of a checkpoint; ignored (uniform again) when its clips or bins differ."""
        if tuple(state["visits"].shape) == tuple(self.visits.shape):
            self.visits.copy_(state["visits"])
            self.fails.copy_(state["fails"])

    def sample(
        self, n: int, generator: torch.Generator | None = None, start_prob: float = 0.0
    ) -> tuple[Tensor, Tensor]:
        """n (clip_ids, times): a bin by :meth:`probabilities`, the time uniform in it; a share
        ``start_prob`` starts at t = 0 of the drawn clip."""
        dev = self.visits.device
        flat = torch.multinomial(self.probabilities().flatten(), n, replacement=True,
                                 generator=generator)  # fmt: skip
        clips, b = flat // self.shape[1], flat % self.shape[1]
        u = torch.rand(n, generator=generator, device=dev, dtype=torch.float64)
        times = self.bin_start[b] + u * self.bin_len[clips, b]
        at_start = torch.rand(n, generator=generator, device=dev) < start_prob
        return clips, torch.where(at_start, torch.zeros_like(times), times)
