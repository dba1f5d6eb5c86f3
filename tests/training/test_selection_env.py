"""The selection MDP in simulation: the ideal-removal model, the physical one, determinism, and a
tiny PPO run that is stopped and resumed."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from unveiler.core.types import Outcome
from unveiler.nn.checkpoints import read_metadata, save_checkpoint
from unveiler.selectors.sre import SRENetwork, sre_config
from unveiler.sim import ClutterEnv, SceneSpec, generate_scene
from unveiler.training.ppo import PPOConfig, train_ppo
from unveiler.training.selection_env import IdealRemoval, MDPConfig, PhysicalPushGrasp, SelectionEnv

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def covered_case():
    return generate_scene(SceneSpec((4, 5), "full", "procedural-unseen"), 11)


def test_ideal_removal_refuses_a_covered_target_and_removes_a_free_blocker(covered_case):
    env = ClutterEnv()
    _, info = env.reset(options={"case": covered_case})
    obs = info["observation"]
    assert obs.target_index is None  # fully covered
    labels = env.oracle_labels()
    assert not labels.target_graspable
    blocker = env.acceptable_masks()[0]
    n_before, bodies = obs.n_objects, set(env.world.objects)
    _, reward, terminated, truncated, info = env.step_ideal(blocker)
    assert info["outcome"] is Outcome.OBSTACLE_REMOVED and info["transition"] == "ideal"
    assert not terminated and not truncated and reward == 0.0
    assert len(env.world.objects) == len(bodies) - 1 and info["grasped_body"] not in env.world.objects
    assert env.current_observation.n_objects <= n_before
    env.close()


def test_ideal_removal_failed_attempt_changes_nothing(covered_case):
    env = ClutterEnv()
    env.reset(options={"case": covered_case})
    labels = env.oracle_labels()
    groups = env.mask_bodies()
    # An object with something resting on it is not free: the attempt fails and nothing moves.
    covered = next((i for i, g in enumerate(groups) if any(g[0] in lower for upper, lower in labels.rests_on.items() if upper != g[0])), None)
    if covered is None:
        pytest.skip("no visible object of this scene carries another")
    before = {b: p.copy() for b, p in env.world.positions().items()}
    _, _, terminated, _, info = env.step_ideal(covered)
    assert info["outcome"] is Outcome.NO_VALID_ACTION and not terminated
    assert set(env.world.objects) == set(before) and env.steps == 1
    with pytest.raises(ValueError, match="visible objects"):
        env.step_ideal(99)
    env.close()


def test_selection_env_is_deterministic_and_rewards_by_eq_2():
    mdp = MDPConfig(n_objects=(3, 5), object_set="procedural-seen", horizon=4)

    def play(seed):
        env = SelectionEnv(IdealRemoval(), mdp)
        _, info = env.reset(seed=seed)
        trace, rng = [info["scene"]], np.random.default_rng(0)
        done = False
        while not done:
            assert info["action_mask"].sum() == info["observation"].n_objects
            _, reward, terminated, truncated, info = env.step(int(rng.integers(info["observation"].n_objects)))
            assert reward == pytest.approx(sum(info["reward_terms"].values()))
            trace.append((info["outcome"].value, round(reward, 6)))
            done = terminated or truncated
        assert len(trace) - 1 <= mdp.horizon and info["transition"] == "ideal"
        env.close()
        return trace

    assert play(5) == play(5)
    assert 3 <= play(6)[0]["n_objects"] <= 5


def test_physical_transition_runs_the_executor():
    env = SelectionEnv(PhysicalPushGrasp("analytic"), MDPConfig(n_objects=(3, 4), object_set="procedural-seen", occlusions=("none",), horizon=2))
    _, info = env.reset(seed=1)
    _, _, _, _, info = env.step(info["observation"].target_index)
    assert info["transition"] == "physical:analytic"
    assert info["outcome"] in set(Outcome)
    env.close()


@pytest.mark.slow
def test_tiny_ppo_run_resumes(tmp_path):
    torch.manual_seed(0)
    config = replace(sre_config(input_size=48, resnet_width=8, latent_dim=32, mlp_hidden=32, model_dim=32, ff_dim=32), name="custom")
    init = save_checkpoint(tmp_path / "init.safetensors", SRENetwork(config), "sre", config.to_dict())
    mdp = MDPConfig(n_objects=(2, 3), object_set="procedural-seen", horizon=3)
    ppo = PPOConfig(iterations=1, episodes_per_iteration=2, epochs=1, minibatch_size=4, workers=1, threads=1, value_warmup_iterations=1, mdp=mdp)
    out = tmp_path / "run"
    first = train_ppo(ppo, out, init=init, model=config, progress=False)
    assert first["iteration"] == [1]
    # The first round warms the value head up: nothing else may have moved.
    before, after = load_file(init), load_file(out / "sre-custom.safetensors")
    moved = {name for name in before if not torch.equal(before[name], after[name])}
    assert moved and all(name.startswith("value_head.") for name in moved)
    resumed = train_ppo(replace(ppo, iterations=2), out, init=init, model=config, progress=False)
    assert resumed["iteration"] == [1, 2]
    assert resumed["env_steps"][1] > resumed["env_steps"][0]
    assert json.loads((out / "curves.json").read_text())["iteration"] == [1, 2]
    meta = read_metadata(out / "sre-custom.safetensors")
    assert meta["transition"] == "ideal" and meta["iterations"] == 2


def test_greedy_returns_sum_the_rewards_of_each_episode():
    from unveiler import make_selector
    from unveiler.training.ppo import greedy_returns

    env = SelectionEnv(IdealRemoval(), MDPConfig(n_objects=(3, 4), object_set="procedural-seen", horizon=3))
    result = greedy_returns(make_selector("heuristic"), env, [21, 22])
    assert result["episodes"] == 2 and all(1 <= n <= 3 for n in result["lengths"])
    assert result["mean_return"] == pytest.approx(np.mean(result["returns"]))
    assert result["mean_length"] == pytest.approx(np.mean(result["lengths"]))
    assert result == greedy_returns(make_selector("heuristic"), env, [21, 22])  # deterministic
    env.close()
