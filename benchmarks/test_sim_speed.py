"""Simulation benchmarks (`make bench`). DESIGN section 9's budget: one push-grasp step with
12 objects, including the next observation, <= 0.5 s on one core."""

import pytest

from unveiler import Outcome, make_executor
from unveiler.core.geometry import Workspace
from unveiler.sim import ClutterEnv, SceneSpec, generate_scene
from unveiler.sim.cameras import default_cameras
from unveiler.sim.observe import render_heightmap
from unveiler.sim.scenes import instantiate
from unveiler.sim.world import World

SPEC = SceneSpec((12, 12), "partial", "unseen")


@pytest.fixture(scope="module")
def case12():
    return generate_scene(SPEC, 5)


@pytest.fixture(scope="module")
def env():
    environment = ClutterEnv(SPEC)
    yield environment
    environment.close()


def test_push_grasp_step_12_objects(benchmark, env, case12):
    """env.step: the primitive, settling, two renders, fusion, masks and the oracle."""

    def setup():
        _, info = env.reset(options={"case": case12})
        obs = info["observation"]
        plan = make_executor("analytic").plan(obs, 0)
        return (plan.grasp,), {}

    _, _, _, _, info = benchmark.pedantic(env.step, setup=setup, rounds=8, iterations=1)
    assert isinstance(info["outcome"], Outcome) and info["outcome"] not in (Outcome.SIM_FAULT, Outcome.NO_VALID_ACTION)
    assert info["observation"].heightmap.shape == (100, 100)


def test_observation_12_objects(benchmark, env, case12):
    """Two renders + fusion + masks + oracle, without physics."""
    env.reset(options={"case": case12})
    benchmark(env._observe)
    obs = env.current_observation
    assert obs is not None and obs.heightmap.shape == (100, 100) and obs.n_objects >= 8


@pytest.mark.parametrize("size,focal", [(128, 115.0), (256, 230.0), (384, 345.0)])
def test_render_two_cameras(benchmark, case12, size, focal):
    world = World()
    instantiate(world, case12)
    cameras = default_cameras(size, size, focal)
    fused = benchmark(render_heightmap, world, cameras, Workspace())
    assert fused.heightmap.shape == (100, 100)
    world.close()
