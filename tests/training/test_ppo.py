"""PPO's math on hand-built numbers, the reward of Eq. 2, and padding that leaves the policy alone."""

import math

import numpy as np
import pytest
import torch

from unveiler.selectors.sre import SRENetwork, sre_config, sre_inputs, stack_inputs
from unveiler.synthetic import observe, random_scene
from unveiler.training.ppo import PPOConfig, explained_variance, gae, masked_entropy, masked_log_probs, ppo_loss
from unveiler.training.selection_env import MDPConfig, RewardConfig, StepFacts, step_reward, target_visible_fraction


def test_gae_by_hand():
    rewards, values = np.array([1.0, 0.0, 2.0]), np.array([0.5, 0.2, 0.1])
    gamma, lam = 0.9, 0.8
    # deltas: 1 + 0.9*0.2 - 0.5 = 0.68; 0 + 0.9*0.1 - 0.2 = -0.11; 2 + 0.9*0 - 0.1 = 1.9 (terminated)
    a2 = 1.9
    a1 = -0.11 + 0.72 * a2
    a0 = 0.68 + 0.72 * a1
    advantages, returns = gae(rewards, values, 0.0, gamma, lam)
    np.testing.assert_allclose(advantages, [a0, a1, a2])
    np.testing.assert_allclose(returns, advantages + values)


def test_gae_limits_and_bootstrap():
    rng = np.random.default_rng(0)
    rewards, values = rng.normal(size=6), rng.normal(size=6)
    gamma = 0.95
    # lambda = 1: Monte-Carlo return minus the value; lambda = 0: the one-step TD error.
    advantages, _ = gae(rewards, values, 0.0, gamma, 1.0)
    mc = np.array([sum(gamma**k * r for k, r in enumerate(rewards[t:])) for t in range(6)])
    np.testing.assert_allclose(advantages, mc - values)
    advantages, _ = gae(rewards, values, 0.0, gamma, 0.0)
    np.testing.assert_allclose(advantages, rewards + gamma * np.append(values[1:], 0.0) - values)
    # A truncated episode bootstraps from V(s_T): it adds (gamma lam)^(T-1-t) gamma V(s_T).
    with_boot, _ = gae(rewards, values, 2.0, gamma, 0.5)
    without, _ = gae(rewards, values, 0.0, gamma, 0.5)
    np.testing.assert_allclose(with_boot - without, [(gamma * 0.5) ** (5 - t) * gamma * 2.0 for t in range(6)])
    with pytest.raises(ValueError, match="rewards and values"):
        gae(rewards, values[:3], 0.0, gamma, 0.5)


def test_ppo_loss_by_hand():
    old = torch.zeros(4)
    ratios = torch.tensor([1.5, 0.5, 1.1, 0.7])
    new = ratios.log()
    advantages = torch.tensor([1.0, 1.0, -2.0, -1.0])
    values, returns, entropy = torch.tensor([0.0, 1.0, 2.0, 3.0]), torch.tensor([1.0, 1.0, 0.0, 3.0]), torch.tensor([0.5, 0.5, 1.0, 1.0])
    loss, stats = ppo_loss(new, old, advantages, values, returns, entropy, clip=0.2, value_coef=0.5, entropy_coef=0.1)
    # min(rho A, clip(rho) A): 1.5*1 vs 1.2*1 -> 1.2; 0.5 vs 0.8 -> 0.5; -2.2 vs -2.2 -> -2.2; -0.7 vs -0.8 -> -0.8
    surrogate = (1.2 + 0.5 - 2.2 - 0.8) / 4
    value_loss = (1 + 0 + 4 + 0) / 4
    assert stats["policy_loss"] == pytest.approx(-surrogate)
    assert stats["value_loss"] == pytest.approx(value_loss)
    assert stats["entropy"] == pytest.approx(0.75)
    assert float(loss) == pytest.approx(-surrogate + 0.5 * value_loss - 0.1 * 0.75)
    assert stats["clip_fraction"] == pytest.approx(0.75)  # 1.5, 0.5 and 0.7 are outside [0.8, 1.2]
    expected_kl = float(((ratios - 1) - ratios.log()).mean())
    assert stats["approx_kl"] == pytest.approx(expected_kl)


def test_ppo_gradient_is_zero_where_the_clip_binds():
    new = torch.tensor([math.log(1.5), math.log(1.1)], requires_grad=True)
    loss, _ = ppo_loss(new, torch.zeros(2), torch.tensor([1.0, 1.0]), torch.zeros(2), torch.zeros(2), torch.zeros(2), 0.2, 0.0, 0.0)
    loss.backward()
    assert new.grad[0] == 0.0  # ratio 1.5 > 1.2 with A > 0: clipped, no gradient
    assert new.grad[1] == pytest.approx(-1.1 / 2)  # d(-rho A / 2)/d log rho = -rho A / 2


def test_masked_categorical_entropy_and_gradient():
    logits = torch.tensor([[0.0, math.log(3.0), -math.inf]], requires_grad=True)
    log_probs = masked_log_probs(logits)
    np.testing.assert_allclose(log_probs.exp().detach().numpy(), [[0.25, 0.75, 0.0]], atol=1e-7)
    entropy = masked_entropy(log_probs)
    assert float(entropy.detach()) == pytest.approx(-(0.25 * math.log(0.25) + 0.75 * math.log(0.75)))
    entropy.sum().backward()
    assert torch.isfinite(logits.grad).all()


def test_padding_does_not_change_the_policy():
    torch.manual_seed(0)
    config = sre_config(input_size=48, resnet_width=8, latent_dim=32, mlp_hidden=32, model_dim=32, ff_dim=32)
    network = SRENetwork(config).eval()
    rng = np.random.default_rng(3)
    small = observe(*random_scene(rng, n_objects=3))
    large = observe(*random_scene(rng, n_objects=6))
    inputs = [sre_inputs(small, config), sre_inputs(large, config)]
    with torch.no_grad():
        alone = masked_log_probs(network(*inputs[0], torch.ones(1, small.n_objects, dtype=torch.bool))[0])[0]
        padded_logits, _ = network(*stack_inputs(inputs, config))
    padded = masked_log_probs(padded_logits)[0]
    np.testing.assert_allclose(padded[: small.n_objects].numpy(), alone.numpy(), atol=1e-5)
    assert torch.isinf(padded[small.n_objects :]).all()


def test_explained_variance():
    target = np.array([1.0, 2.0, 3.0])
    assert explained_variance(target, target) == pytest.approx(1.0)
    assert explained_variance(np.full(3, 2.0), target) == pytest.approx(0.0)
    assert math.isnan(explained_variance(target, np.ones(3)))


def facts(**changes) -> StepFacts:
    base = dict(chose_target=False, target_accessible=False, success=False, t=2, visible_before=0.2, visible_after=0.6, needed_before=3, needed_after=1)
    return StepFacts(**{**base, **changes})


def test_reward_terms_of_eq_2():
    config = RewardConfig(alpha=1.0, beta=0.5, access_bonus=0.2, premature_penalty=0.1, exposure_weight=0.3, clearance_weight=0.1, step_penalty=-0.05)
    total, terms = step_reward(facts(), config, horizon=10)  # an obstacle removal: exposure 0.4, clearance 2
    assert terms == pytest.approx({"success": 0.0, "access": 0.0, "occlusion": 0.3 * 0.4 + 0.1 * 2, "step": -0.05})
    assert total == pytest.approx(0.12 + 0.2 - 0.05)
    total, terms = step_reward(facts(chose_target=True, target_accessible=True, success=True, t=4), config, horizon=10)
    assert terms["success"] == pytest.approx(1.0 * (1 + 0.5 * 6 / 10))
    assert terms["access"] == pytest.approx(0.2) and terms["occlusion"] == 0.0  # the occlusion term is for obstacles only
    _, terms = step_reward(facts(chose_target=True, target_accessible=False), config, horizon=10)
    assert terms["access"] == pytest.approx(-0.1) and terms["success"] == 0.0


def test_configs_refuse_bad_values():
    with pytest.raises(ValueError, match="step_penalty"):
        RewardConfig(step_penalty=0.0)
    with pytest.raises(ValueError, match="exposure_weight"):
        RewardConfig(exposure_weight=-1.0)
    with pytest.raises(ValueError, match="n_objects"):
        MDPConfig(n_objects=(1, 12))
    with pytest.raises(ValueError, match="occlusions"):
        MDPConfig(occlusions=("some",))
    with pytest.raises(ValueError, match="transition"):
        PPOConfig(transition="teleport")
    with pytest.raises(ValueError, match="clip"):
        PPOConfig(clip=1.5)


def test_target_visible_fraction():
    rng = np.random.default_rng(1)
    obs = observe(*random_scene(rng, n_objects=4))
    footprint = int((obs.target_reference > 0).sum())
    assert target_visible_fraction(obs) == pytest.approx(min(1.0, obs.masks[obs.target_index].sum() / footprint))
    hidden = observe(*random_scene(np.random.default_rng(2), n_objects=6, hidden_target=True))
    assert target_visible_fraction(hidden) == 0.0
    assert target_visible_fraction(None) == 0.0


def test_shipped_fine_tuned_weights_load_by_name_and_say_how_they_were_made():
    from unveiler import make_selector
    from unveiler.nn.checkpoints import read_metadata
    from unveiler.nn.shipping import weights_folder

    meta = read_metadata(weights_folder() / "sre-compact-ppo.safetensors")
    assert meta["transition"] in ("ideal", "physical") and meta["env_steps"] > 0 and meta["command"].startswith("unveiler ppo")
    selector = make_selector("sre", weights="sre-compact-ppo.safetensors")
    obs = observe(*random_scene(np.random.default_rng(4), n_objects=8))
    assert np.isclose(selector.select(obs).probs.sum(), 1.0)


def test_masked_kl_by_hand():
    from unveiler.training.ppo import masked_kl

    p = torch.tensor([[0.25, 0.75, 0.0]])
    q = torch.tensor([[0.5, 0.5, 0.0]])
    log_p, log_q = p.log(), q.log()  # log 0 = -inf on the padded slot
    expected = 0.25 * math.log(0.25 / 0.5) + 0.75 * math.log(0.75 / 0.5)
    assert float(masked_kl(log_p, log_q)) == pytest.approx(expected)
    assert float(masked_kl(log_p, log_p)) == pytest.approx(0.0)
