import numpy as np
import pytest
import trimesh
from gymnasium.utils.env_checker import check_env

from unveiler import FactorisedPolicy, Outcome, make_executor, make_selector, run_episode
from unveiler.sim import ClutterEnv, MaskDegradation, Oracle, SceneCase, SceneSpec, generate_scene
from unveiler.sim.objects import model_from_mesh
from unveiler.sim.scenes import occlusion_holds
from unveiler.sim.world import World

pytestmark = pytest.mark.sim
CUBE = model_from_mesh("cube", trimesh.creation.box((0.03, 0.03, 0.04)))
PLATE = model_from_mesh("plate", trimesh.creation.box((0.07, 0.07, 0.02)))


def test_same_seed_same_scene_and_json_replays_it(tmp_path):
    spec = SceneSpec((4, 6), "partial", "procedural-unseen")
    a, b = generate_scene(spec, 3), generate_scene(spec, 3)
    assert a.to_dict() == b.to_dict()
    assert generate_scene(spec, 4).to_dict() != a.to_dict()
    path = a.save(tmp_path / "case.json")
    loaded = SceneCase.load(path)
    assert loaded.to_dict() == a.to_dict()
    env = ClutterEnv(spec)
    _, first = env.reset(options={"case": a})
    _, again = env.reset(options={"case": path})
    assert first["observation"] == again["observation"]
    env.close()


@pytest.mark.parametrize("level", ["partial", "full"])
def test_occlusion_is_measured_as_requested(level):
    spec = SceneSpec((5, 7), level, "procedural-unseen")
    for seed in (0, 1):
        case = generate_scene(spec, seed)
        assert occlusion_holds(level, case.visible_fraction)
        assert 5 <= len(case.objects) <= 7 or len(case.objects) >= spec.n_objects[0]
        assert case.attempts >= 1 and sum(case.rejections.values()) == case.attempts - 1
    env = ClutterEnv(spec)
    _, info = env.reset(options={"case": case})
    obs = info["observation"]
    if level == "full":
        assert obs.target_index is None  # fully occluded: not visible from above
    else:
        assert obs.target_index is not None
    env.close()


def test_oracle_on_built_stacks():
    world = World()
    oracle = Oracle()
    target = world.add_object(CUBE, (0.0, 0.0, 0.021))
    world.add_object(CUBE, (0.15, 0.15, 0.021))
    world.settle()
    free = oracle.label(world, target)
    assert free.target_graspable and free.acceptable == (target,)
    lid = world.add_object(PLATE, (0.0, 0.0, 0.052))
    world.settle()
    stacked = oracle.label(world, target)
    assert not stacked.target_graspable
    assert stacked.acceptable == (lid,) and stacked.rests_on[lid] == frozenset({target})
    assert stacked.removals_needed[lid] == 0 and stacked.total_removals == 1
    world.close()


def test_oracle_sees_neighbours_that_block_the_fingers():
    world = World()
    target = world.add_object(CUBE, (0.0, 0.0, 0.021))
    ring = [world.add_object(CUBE, (0.032 * np.cos(a), 0.032 * np.sin(a), 0.021)) for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    world.settle()
    labels = Oracle().label(world, target)
    assert not labels.target_graspable
    assert set(labels.acceptable) <= set(ring) and labels.acceptable
    world.close()


def test_env_passes_the_gymnasium_checker():
    env = ClutterEnv(SceneSpec((2, 3), "partial", "procedural-unseen"))
    check_env(env, skip_render_check=True)
    env.close()


def test_oracle_and_heuristic_episodes_run_and_record():
    env = ClutterEnv(SceneSpec((3, 5), "partial", "procedural-unseen"), max_steps=6)
    oracle_policy = FactorisedPolicy(make_selector("oracle", env=env), make_executor("analytic"), fallback=True)
    record = run_episode(oracle_policy, env, max_steps=6, seed=11)
    assert record.error is None and 1 <= record.n_steps <= 6
    assert all(s.acceptable is not None for s in record.steps)
    assert all(s.selection_correct for s in record.steps)  # the oracle picks from its own set
    heuristic = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"))
    record = run_episode(heuristic, env, max_steps=6, seed=11)
    assert record.error is None and record.steps[0].outcome in set(Outcome)
    env.close()


def test_degraded_masks_are_seeded():
    spec = SceneSpec((6, 8), "none", "procedural-unseen")
    case = generate_scene(spec, 2)
    true_env = ClutterEnv(spec)
    noisy_env = ClutterEnv(spec, degradation=MaskDegradation(merge=0.5, split=0.3, drop=0.1))
    _, clean = true_env.reset(options={"case": case})
    _, noisy = noisy_env.reset(options={"case": case})
    _, noisy_again = noisy_env.reset(options={"case": case})
    assert noisy["observation"] == noisy_again["observation"]
    assert noisy["observation"].n_objects != clean["observation"].n_objects or not noisy["observation"] == clean["observation"]
    true_env.close()
    noisy_env.close()
