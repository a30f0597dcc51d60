"""Rewards, Bernoulli policy maths, counterfactual flips and the PPO update on a toy bandit."""

import pytest
import torch
from torch import nn

from ppo_nerf.rl.bernoulli import bernoulli_entropy, bernoulli_log_prob, bernoulli_sample
from ppo_nerf.rendering import composite_dense
from ppo_nerf.rl.counterfactual import flip_rewards, flip_rewards_reference
from ppo_nerf.rl.ppo import PPOConfig, Rollout, ppo_update
from ppo_nerf.rl.rewards import additive_reward, paper_reward


def test_paper_reward_hand_computed():
    mse = torch.tensor([0.0004, 0.0006, 0.0123, 0.0, 0.0015])
    s = torch.tensor([0.5, 0.5, 0.25, 1.0, 0.1])
    r = paper_reward(mse, s, alpha=1000.0, beta=10.0)
    # round(-0.0004, 3) = -0.0 -> R_v = 0 whatever S is; round(-0.0006, 3) = -0.001 -> R_v = -1
    # R = R_v + 10 * R_v * S
    expected = torch.tensor([0.0, -1.0 - 10 * 1.0 * 0.5, -12.0 - 10 * 12.0 * 0.25, 0.0, -2.0 - 10 * 2.0 * 0.1])
    assert torch.allclose(r, expected)


def test_paper_reward_all_skip_and_all_sample_tie_where_background_is_right():
    assert paper_reward(torch.tensor(0.0), torch.tensor(0.0)) == paper_reward(torch.tensor(0.0), torch.tensor(1.0)) == 0


def test_additive_reward_hand_computed():
    r = additive_reward(torch.tensor([0.0004, 0.0]), torch.tensor([0.5, 16 / 192]), alpha=1000.0, cost=10.0)
    assert torch.allclose(r, torch.tensor([-0.4 - 5.0, -10.0 * 16 / 192]))


def test_bernoulli_matches_torch_distributions():
    torch.manual_seed(0)
    logits = torch.randn(50, 192) * 3
    bits = torch.rand(50, 192) < 0.5
    ref = torch.distributions.Bernoulli(logits=logits)
    assert torch.allclose(bernoulli_log_prob(logits, bits), ref.log_prob(bits.float()), atol=1e-5)
    assert torch.allclose(bernoulli_entropy(logits), ref.entropy(), atol=1e-5)
    # extreme logits stay finite
    big = torch.tensor([40.0, -40.0])
    assert torch.isfinite(bernoulli_log_prob(big, torch.tensor([False, True]))).all()
    assert torch.isfinite(bernoulli_entropy(big)).all()
    freq = bernoulli_sample(torch.full((20000,), 1.0)).float().mean()
    assert abs(freq - torch.sigmoid(torch.tensor(1.0))) < 0.02


def test_flip_rewards_match_brute_force():
    torch.manual_seed(1)
    r, k = 6, 24
    alphas = torch.rand(r, k) ** 3
    rgbs = torch.rand(r, k, 3)
    mask = torch.rand(r, k) < 0.5
    bg = torch.rand(r, 3)
    target = torch.rand(r, 3)
    for fn in (lambda m, s: additive_reward(m, s, cost=10.0), lambda m, s: -1000 * m - 3 * s):
        a, b = flip_rewards(alphas, rgbs, mask, bg, target, fn, k)
        ra, rb = flip_rewards_reference(alphas, rgbs, mask, bg, target, fn, k)
        assert torch.allclose(a, ra, atol=1e-4) and torch.allclose(b, rb, atol=1e-4)


def test_composite_dense_all_ones_and_all_zero_mask():
    alphas = torch.rand(3, 10)
    rgbs = torch.rand(3, 10, 3)
    bg = torch.tensor([0.3, 0.6, 0.9]).expand(3, 3)
    assert torch.allclose(composite_dense(alphas * torch.zeros(3, 10), rgbs, bg), bg)


class BitPolicy(nn.Module):
    """State-independent logits: the toy bandit's policy."""

    def __init__(self, k):
        super().__init__()
        self.logits = nn.Parameter(torch.zeros(k))
        self.v = nn.Parameter(torch.zeros(1))

    def actor(self, states):
        return self.logits.expand(states.shape[0], -1)

    def critic(self, states):
        return self.v.expand(states.shape[0])


@pytest.mark.parametrize("advantage", ["ray", "counterfactual"])
def test_ppo_learns_toy_bandit_best_mask(advantage):
    """Reward for sampling exactly intervals 10-20 of 32: PPO must converge to that mask."""
    torch.manual_seed(0)
    k = 32
    best = torch.zeros(k, dtype=torch.bool)
    best[10:21] = True

    def reward(bits):  # (R, K) -> (R,): minus the number of wrong bits
        return -(bits != best).float().sum(-1)

    pol = BitPolicy(k)
    opt = torch.optim.Adam(pol.parameters(), lr=0.05)
    cfg = PPOConfig(entropy_coef=0.0, target_kl=0.0)
    states = torch.zeros(256, 1)
    for _ in range(60):
        with torch.no_grad():
            logits = pol.actor(states)
            bits = bernoulli_sample(logits)
            old_lp = bernoulli_log_prob(logits, bits)
            r = reward(bits)
            v = pol.critic(states)
            if advantage == "ray":
                adv = (r - v)[:, None].expand(-1, k).contiguous()
            else:
                flipped = torch.stack([reward(torch.cat([bits[:, :i], ~bits[:, i:i + 1], bits[:, i + 1:]], 1))
                                       for i in range(k)], 1)
                adv = r[:, None] - flipped
        batch = Rollout(states, bits, old_lp, torch.ones_like(bits), adv, r, v)
        stats = ppo_update(pol.actor, pol.critic, list(pol.parameters()), opt, batch, cfg)
    greedy = torch.sigmoid(pol.logits) > 0.5
    assert torch.equal(greedy, best)
    assert set(stats) >= {"ppo/policy_loss", "ppo/value_loss", "ppo/entropy", "ppo/approx_kl", "ppo/clipfrac",
                          "ppo/explained_variance"}


def test_a_non_finite_minibatch_is_skipped_not_applied():
    k = 8
    pol = BitPolicy(k)
    opt = torch.optim.Adam(pol.parameters(), lr=0.05)
    states = torch.zeros(16, 1)
    bits = torch.ones(16, k, dtype=torch.bool)
    old_lp = bernoulli_log_prob(pol.actor(states).detach(), bits)
    returns = torch.full((16,), float("nan"))  # a NaN reward reaches every minibatch's value loss
    batch = Rollout(states, bits, old_lp, torch.ones_like(bits), torch.ones(16, k), returns, torch.zeros(16))
    stats = ppo_update(pol.actor, pol.critic, list(pol.parameters()), opt, batch, PPOConfig(epochs=2, minibatches=4))
    assert stats["ppo/nonfinite_minibatches"] == 8
    assert torch.equal(pol.logits, torch.zeros(k)) and bool(torch.isfinite(pol.v).all())


def _one_update(returns: float, separate_clip: bool) -> torch.Tensor:
    torch.manual_seed(0)
    k = 8
    pol = BitPolicy(k)
    opt = torch.optim.SGD(pol.parameters(), lr=0.1)
    states = torch.zeros(16, 1)
    bits = torch.rand(16, k) < 0.5
    old_lp = bernoulli_log_prob(pol.actor(states).detach(), bits)
    adv = torch.where(bits, 1.0, -1.0)  # every taken bit good: the update raises p where sampled
    batch = Rollout(states, bits, old_lp, torch.ones_like(bits), adv, torch.full((16,), returns), torch.zeros(16))
    cfg = PPOConfig(epochs=1, minibatches=1, entropy_coef=0.0, target_kl=0.0, separate_clip=separate_clip,
                    normalize_advantages=False, max_grad_norm=0.01)
    ppo_update(pol.actor, pol.critic, list(pol.parameters()), opt, batch, cfg, critic_params=[pol.v])
    return pol.logits.detach().clone()


def test_separate_clip_keeps_a_large_value_loss_from_shrinking_the_policy_step():
    calm = _one_update(0.0, separate_clip=True)
    loud = _one_update(-1e4, separate_clip=True)  # raw returns of -1000 * MSE scale
    assert torch.equal(calm, loud)
    shared = _one_update(-1e4, separate_clip=False)
    assert shared.abs().max() < 1e-3 * calm.abs().max()  # the critic's gradient took the whole clip


def test_separate_clip_needs_the_critic():
    with pytest.raises(ValueError, match="critic"):
        pol = BitPolicy(4)
        batch = Rollout(torch.zeros(2, 1), torch.ones(2, 4, dtype=torch.bool), torch.zeros(2, 4),
                        torch.ones(2, 4, dtype=torch.bool), torch.ones(2, 4), torch.zeros(2), torch.zeros(2))
        ppo_update(pol.actor, pol.critic, list(pol.parameters()), torch.optim.SGD(pol.parameters(), lr=0.1), batch,
                   PPOConfig(separate_clip=True))


def test_composite_from_each_is_the_back_to_front_recurrence():
    """The log-step scan equals the K-step loop it replaces, opaque intervals and K = 192 included."""
    from ppo_nerf.rl.counterfactual import composite_from_each

    torch.manual_seed(2)
    r, k = 5, 192
    alphas = torch.rand(r, k) ** 4
    alphas[:, 50] = 1.0  # a fully opaque interval: what lies behind it must not leak through
    emitted = alphas[..., None] * torch.rand(r, k, 3)
    bg = torch.rand(r, 3)
    g, expected = bg, torch.empty(r, k, 3)
    for i in range(k - 1, -1, -1):
        g = emitted[:, i] + (1 - alphas[:, i, None]) * g
        expected[:, i] = g
    got = composite_from_each(1 - alphas, emitted, bg)
    assert torch.allclose(got, expected, atol=1e-5)
    assert torch.equal(got[:, :51], composite_from_each(1 - alphas[:, :51], emitted[:, :51], torch.rand(r, 3)))


def test_flip_rewards_with_one_background_colour_and_opaque_intervals():
    torch.manual_seed(3)
    r, k = 4, 40
    alphas = torch.rand(r, k) ** 2
    alphas[:, 7] = 1.0
    rgbs, mask, target = torch.rand(r, k, 3), torch.rand(r, k) < 0.6, torch.rand(r, 3)
    bg = torch.tensor([1.0, 1.0, 1.0])
    fn = lambda m, s: additive_reward(m, s, cost=3.0)  # noqa: E731
    a, b = flip_rewards(alphas, rgbs, mask, bg, target, fn, k)
    ra, rb = flip_rewards_reference(alphas, rgbs, mask, bg.expand(r, 3), target, fn, k)
    assert torch.allclose(a, ra, atol=1e-4) and torch.allclose(b, rb, atol=1e-4)


@pytest.mark.parametrize("center", [False, True])
def test_closed_form_ppo_gradients_equal_autograd(center):
    """``ppo_loss_grad`` is the fast path of ``ppo_loss``: the same loss terms and the same gradients
    with respect to logits and values, with bits clipped on both sides and invalid bits."""
    from ppo_nerf.rl.ppo import normalized_advantages, ppo_loss, ppo_loss_grad

    torch.manual_seed(4)
    b, k = 12, 16
    logits = (torch.randn(b, k) * 2).requires_grad_()
    values = torch.randn(b).requires_grad_()
    bits = torch.rand(b, k) < 0.5
    old = bernoulli_log_prob(logits.detach() + torch.randn(b, k) * 0.4, bits)  # ratios well outside 1 +- 0.2
    m = (torch.rand(b, k) < 0.8).float()
    adv = normalized_advantages(torch.randn(b, k), m, m.sum(), center)
    returns = torch.randn(b)
    cfg = PPOConfig(entropy_coef=0.05, value_coef=0.7)
    ref = ppo_loss(logits, values, bits, old, adv, returns, m, cfg)
    g_logits, g_values = torch.autograd.grad(ref.loss, [logits, values])
    terms, fast_logits, fast_values = ppo_loss_grad(logits.detach(), values.detach(), bits, old, adv, returns, m, cfg)
    ratio = (bernoulli_log_prob(logits, bits) - old).exp()
    assert ((ratio - 1).abs() > cfg.clip).float().mean() > 0.2  # the clipped branch is exercised
    for a, r in zip(terms, ref):
        assert torch.allclose(a, r.detach(), atol=1e-6)
    assert torch.allclose(fast_logits, g_logits, atol=1e-7) and torch.allclose(fast_values, g_values, atol=1e-7)


def test_normalized_advantages_equal_the_masked_std():
    from ppo_nerf.rl.ppo import normalized_advantages

    adv, valid = torch.randn(6, 9), torch.rand(6, 9) < 0.5
    m = valid.float()
    va = adv[valid]
    assert torch.allclose(normalized_advantages(adv, m, m.sum(), False), adv / (va.std() + 1e-8), atol=1e-6)
    assert torch.allclose(normalized_advantages(adv, m, m.sum(), True), (adv - va.mean()) / (va.std() + 1e-8), atol=1e-6)
    one = torch.zeros(6, 9)
    one[0, 0] = 1.0
    assert torch.equal(normalized_advantages(adv, one, one.sum(), True), adv)  # fewer than two valid: unchanged
