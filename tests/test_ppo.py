import math

import torch

from polymimic.learn.ppo import (
    PPO,
    PPOConfig,
    RolloutBuffer,
    compute_gae,
    gaussian_kl,
    native_bf16,
)
from polymimic.policy.networks import (
    Actor,
    Critic,
    ObsNormalizer,
    gaussian_log_prob,
    update_normalizers,
)


def test_gae_hand_computed_with_truncation_and_termination():
    g, lam = 0.9, 0.5
    # one env, 3 steps: step 0 ordinary, step 1 truncated (bootstrap from its own final state),
    # step 2 terminated (no bootstrap)
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [0.4], [0.3]])
    nv = torch.tensor([[0.4], [10.0], [99.0]])  # V(s_{t+1}) of the pre-reset next state
    term = torch.tensor([[False], [False], [True]])
    done = torch.tensor([[False], [True], [True]])
    adv, ret = compute_gae(r, v, nv, term, done, g, lam)
    d2 = 3.0 - 0.3  # terminated: no bootstrap
    d1 = 2.0 + g * 10.0 - 0.4  # truncated: bootstraps, but does not chain into step 2
    d0 = 1.0 + g * 0.4 - 0.5
    a1 = d1
    a0 = d0 + g * lam * a1
    torch.testing.assert_close(adv[:, 0], torch.tensor([a0, a1, d2]))
    torch.testing.assert_close(ret, adv + v)


def test_gaussian_log_prob_matches_torch_distributions():
    mean = torch.randn(5, 3)
    std = torch.full((5, 3), 0.2)
    x = torch.randn(5, 3)
    ref = torch.distributions.Normal(mean, std).log_prob(x).sum(-1)
    torch.testing.assert_close(gaussian_log_prob(mean, std, x), ref)


def test_normalizer_running_stats_match_batch_stats():
    norm = ObsNormalizer(3)
    data = torch.randn(1000, 3) * torch.tensor([1.0, 5.0, 0.1]) + torch.tensor([2.0, -1.0, 0.0])
    for chunk in data.split(137):
        norm.update(chunk)
    torch.testing.assert_close(norm.mean, data.mean(0), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(norm.var, data.var(0, unbiased=False), atol=1e-4, rtol=1e-4)
    assert norm(data).abs().max() <= 5.0


def test_normalizers_updated_together_match_one_by_one_and_frozen_ones_stay():
    data = torch.randn(50, 4) * 3 + 1
    together = [ObsNormalizer(4), ObsNormalizer(4), ObsNormalizer(4)]
    together[2].frozen = True
    alone = ObsNormalizer(4)
    for chunk in data.split(17):
        update_normalizers(together, chunk)
        alone.update(chunk)
    for n in together[:2]:
        assert torch.equal(n.mean, alone.mean) and torch.equal(n.var, alone.var)
        assert n.same_map(alone)
    assert torch.equal(together[2].mean, torch.zeros(4)) and not together[2].same_map(alone)


def test_update_inputs_use_each_networks_own_normalizer():
    actor, critic = Actor(3, 2, hidden=(8,)), Critic(3, hidden=(8,))
    ppo = PPO(actor, critic, PPOConfig())
    obs = torch.randn(10, 3) * 3
    update_normalizers((actor.normalizer, critic.normalizer), obs)
    actor_in, critic_in = ppo._normalized_inputs(obs)
    assert critic_in is None and torch.equal(actor_in, actor.normalizer(obs))  # shared
    critic.normalizer.update(obs[:4])  # the critic's statistics move on alone
    actor_in, critic_in = ppo._normalized_inputs(obs)
    assert torch.equal(actor_in, actor.normalizer(obs))
    assert torch.equal(critic_in, critic.normalizer(obs)) and not torch.equal(critic_in, actor_in)


def test_actor_has_fixed_std_and_small_initial_output():
    actor = Actor(10, 4, hidden=(16,), action_std=0.05)
    mean, std = actor.act(torch.randn(7, 10))
    torch.testing.assert_close(std, torch.full((7, 4), 0.05))
    assert mean.abs().max() < 0.1
    assert "log_std" not in dict(actor.named_parameters())  # not learned


def _train_bandit(
    anchor_kl_coef: float = 0.0, unanchored_b: bool = False, bf16: bool | None = False
) -> tuple[float, float]:
    """PPO on reward -(a - 0.5)^2 from a mean near 0, in two contexts A and B (half the envs
    each; ``unanchored_b``: the KL anchor's weight is 0 on B's samples); the final mean action
    in each."""
    torch.manual_seed(0)
    actor = Actor(2, 1, hidden=(16,), action_std=0.3)
    critic = Critic(2, hidden=(16,))
    cfg = PPOConfig(horizon=8, epochs=4, minibatches=2, actor_lr=1e-2, critic_lr=1e-2, gamma=0.0,
                    anchor_kl_coef=anchor_kl_coef, bf16=bf16)  # fmt: skip
    ppo = PPO(actor, critic, cfg)
    obs = torch.zeros(64, 2)
    obs[:32, 0] = obs[32:, 1] = 1.0  # A: envs 0-31, B: envs 32-63
    weight = torch.ones(64)
    if unanchored_b:
        weight[32:] = 0.0
    for _ in range(30):
        buf = RolloutBuffer(8, 64, 2, 1)
        for _ in range(8):
            with torch.no_grad():
                mean, std = actor.act(obs)
                a = mean + std * torch.randn_like(mean)
                buf.add(
                    obs,
                    a,
                    gaussian_log_prob(mean, std, a),
                    -((a[:, 0] - 0.5) ** 2),
                    ppo.value(obs),
                    torch.zeros(64),
                    torch.zeros(64, dtype=torch.bool),
                    torch.ones(64, dtype=torch.bool),
                    weight,
                )
        stats = ppo.update(buf)
    assert ("anchor_kl" in stats) == (anchor_kl_coef > 0)
    final = actor.act(obs)[0][:, 0]
    return final[:32].mean().item(), final[32:].mean().item()


def test_ppo_update_improves_a_bandit():
    for final in _train_bandit():
        assert math.isclose(final, 0.5, abs_tol=0.15), final


def test_bf16_update_improves_the_bandit_too_and_none_means_where_the_cpu_has_it():
    """bf16 autocast (slow but exact enough where the CPU emulates it: a tiny network) learns
    the same optimum; ``bf16=None`` resolves to bf16 exactly on CPUs with bf16 instructions."""
    for final in _train_bandit(bf16=True):
        assert math.isclose(final, 0.5, abs_tol=0.15), final
    caps = torch.cpu.get_capabilities()
    native = bool(caps.get("avx512_bf16") or caps.get("amx_bf16"))
    ppo = PPO(Actor(2, 1, hidden=(4,)), Critic(2, hidden=(4,)), PPOConfig(bf16=None))
    assert ppo.bf16 is native
    assert not native_bf16(torch.device("meta"))  # another device: fp32 unless asked


def test_anchor_kl_holds_the_policy_near_where_it_started():
    """With the KL penalty to the initial policy the mean stops short of the optimum 0.5: the
    penalty's gradient (coef * mean / std^2) balances the advantage's."""
    (free, _), (anchored, _) = _train_bandit(), _train_bandit(anchor_kl_coef=2.0)
    assert 0.05 < anchored < free - 0.25, (anchored, free)


def test_anchor_kl_leaves_the_unanchored_samples_free():
    """--adapt's unanchored clips: a zero anchor weight on context B's samples lets B reach the
    optimum as without the anchor, while A stays held."""
    (free_a, free_b), (held_a, free_b_anchored) = _train_bandit(), _train_bandit(2.0, True)
    assert held_a < free_a - 0.25, (held_a, free_a)
    assert math.isclose(free_b_anchored, 0.5, abs_tol=0.15), (free_b_anchored, free_b)


def test_gaussian_kl_matches_torch_distributions():
    from torch.distributions import Normal, kl_divergence

    mp, sp, mq, sq = (
        torch.randn(4, 3),
        torch.rand(4, 3) + 0.1,
        torch.randn(4, 3),
        torch.rand(4, 3) + 0.1,
    )
    expected = kl_divergence(Normal(mp, sp), Normal(mq, sq)).sum(-1)
    torch.testing.assert_close(gaussian_kl(mp, sp, mq, sq), expected)


def test_critic_warmup_holds_the_actor():
    import torch

    from polymimic.learn.ppo import PPO, PPOConfig, RolloutBuffer
    from polymimic.policy.networks import Actor, Critic

    torch.manual_seed(0)
    actor, critic = Actor(6, 2, (16,), "relu", 0.1, 0.01), Critic(6, (16,), "relu")
    ppo = PPO(
        actor, critic, PPOConfig(horizon=4, epochs=1, minibatches=1, critic_warmup_iterations=1)
    )
    buf = RolloutBuffer(4, 8, 6, 2)
    buf.obs.normal_()
    buf.actions.normal_()
    buf.rewards.normal_()
    snapshot = lambda m: [p.detach().clone() for p in m.net.parameters()]  # noqa: E731
    a0, c0 = snapshot(actor), snapshot(critic)
    ppo.update(buf)
    assert all(torch.equal(x, y) for x, y in zip(a0, snapshot(actor), strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(c0, snapshot(critic), strict=True))
    ppo.update(buf)
    assert not all(torch.equal(x, y) for x, y in zip(a0, snapshot(actor), strict=True))
    assert PPO(actor, critic, ppo.cfg).num_updates == 0
    fresh = PPO(actor, critic, ppo.cfg)
    fresh.load_state_dict(ppo.state_dict())
    assert fresh.num_updates == 2  # the warm-up is not repeated on resume
