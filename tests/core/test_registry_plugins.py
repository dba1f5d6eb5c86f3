"""Components from outside the package: an installed plugin distribution (entry points) and
``package.module:Class`` specs, through make_selector / make_executor, the RGB-D planner and
``unveiler eval``.

The plugin is a real installed distribution as importlib.metadata sees one: a module and a
``*.dist-info`` folder (METADATA, entry_points.txt) in a folder put on sys.path.
"""

import json
import sys
import textwrap

import numpy as np
import pytest

from tests.fakes import observation_from_boxes, square
from unveiler import available_executors, available_selectors, make_executor, make_selector
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.registry import EnvironmentRequiredError, UnknownComponentError, needs_env

MODULE = "unveiler_test_plugin"
OBS = observation_from_boxes([square((20, 20)), square((50, 50), half=8), square((80, 70))], target=0)

PLUGIN_SOURCE = '''
"""A third party's components, written against unveiler's public API only."""

import numpy as np

from unveiler import make_executor
from unveiler.core.types import Selection


class LargestSelector:
    """Removes the largest visible object (the target when it is the largest)."""

    def __init__(self, bias: float = 0.0) -> None:
        self.bias = bias

    def select(self, obs):
        areas = obs.masks.reshape(obs.n_objects, -1).sum(axis=1).astype(np.float64)
        probs = np.zeros(obs.n_objects)
        probs[int(np.argmax(areas))] = 1.0
        return Selection(probs, int(np.argmax(areas)), info={"plugin": "largest", "bias": self.bias})


class PeekingSelector:
    """Reads the environment like the oracle does: built with env= only."""

    needs_env = True

    def __init__(self, env, pick: int = 0) -> None:
        self.env, self.pick = env, pick

    def select(self, obs):
        probs = np.zeros(obs.n_objects)
        probs[self.pick] = 1.0
        return Selection(probs, self.pick)


class WiderExecutor:
    """The analytic executor with a wider default clearance variant."""

    def __init__(self, variant: str = "clearance") -> None:
        self.inner = make_executor("analytic", variant=variant)
        self.variant = variant

    def plan(self, obs, index):
        return self.inner.plan(obs, index)
'''

ENTRY_POINTS = f"""
[unveiler.selectors]
largest = {MODULE}:LargestSelector
peeking = {MODULE}:PeekingSelector

[unveiler.executors]
wider = {MODULE}:WiderExecutor
"""


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """The plugin distribution ``unveiler-test-plugin`` installed in a folder on sys.path."""
    site = tmp_path / "site"
    dist_info = site / "unveiler_test_plugin-0.1.dist-info"
    dist_info.mkdir(parents=True)
    (site / f"{MODULE}.py").write_text(textwrap.dedent(PLUGIN_SOURCE))
    (dist_info / "METADATA").write_text("Metadata-Version: 2.1\nName: unveiler-test-plugin\nVersion: 0.1\n")
    (dist_info / "entry_points.txt").write_text(ENTRY_POINTS)
    monkeypatch.syspath_prepend(str(site))
    yield site
    sys.modules.pop(MODULE, None)  # the next test's plugin is another folder


def test_plugins_join_the_registry_by_entry_point_name(plugin):
    assert {"largest", "peeking", "heuristic", "oracle", "sre"} <= set(available_selectors())
    assert {"wider", "analytic", "fcn"} <= set(available_executors())
    selector = make_selector("largest", bias=0.5)
    assert type(selector).__module__ == MODULE and selector.bias == 0.5
    assert selector.select(OBS).index == 1
    assert make_executor("wider").plan(OBS, 1).grasp is not None
    assert make_selector("largest[bias=2]").bias == 2  # options in the name, as on the command line


def test_module_class_specs_need_no_registration(plugin):
    selector = make_selector(f"{MODULE}:LargestSelector[bias=1.5]")
    assert selector.bias == 1.5 and selector.select(OBS).index == 1
    assert make_executor(f"{MODULE}:WiderExecutor", variant="sample").variant == "sample"
    assert type(make_selector("unveiler.selectors.heuristic:HeuristicSelector")).__name__ == "HeuristicSelector"
    with pytest.raises(ValueError, match="given both"):
        make_selector(f"{MODULE}:LargestSelector[bias=1]", bias=2)


def test_needs_env_is_read_for_plugins_as_for_builtins(plugin):
    assert needs_env("selector", "peeking") and needs_env("selector", f"{MODULE}:PeekingSelector[pick=1]")
    assert needs_env("selector", "oracle") and needs_env("selector", "noisy") and not needs_env("selector", "largest")
    env = object()
    assert make_selector("peeking", env=env, pick=2).env is env
    assert not hasattr(make_selector("largest", env=env), "env")  # env reaches only what needs it
    with pytest.raises(EnvironmentRequiredError, match="selector 'peeking' reads the simulator's ground truth"):
        make_selector("peeking")
    spec = PolicySpec.parse(f"{MODULE}:PeekingSelector[pick=1]+wider")
    policy = spec.build(env)
    assert policy.selector.env is env and policy.act(OBS).selection.index == 1
    with pytest.raises(EnvironmentRequiredError):
        spec.build()


def test_unknown_plugins_and_modules_say_what_is_wrong(plugin):
    with pytest.raises(UnknownComponentError, match="no module 'no_such_plugin_module'"):
        make_selector("no_such_plugin_module:Sel")
    with pytest.raises(UnknownComponentError, match=f"module '{MODULE}' has no attribute 'Missing'"):
        make_selector(f"{MODULE}:Missing")
    with pytest.raises(UnknownComponentError, match="known selectors: .*largest.*package.module:Class"):
        make_selector("largets")
    with pytest.raises(TypeError, match="has no select"):
        make_selector(f"{MODULE}:WiderExecutor")  # an executor is not a selector


def test_two_distributions_claiming_one_name_are_refused(plugin):
    other = plugin / "another_plugin-1.0.dist-info"
    other.mkdir()
    (other / "METADATA").write_text("Metadata-Version: 2.1\nName: another-plugin\nVersion: 1.0\n")
    (other / "entry_points.txt").write_text(f"[unveiler.selectors]\nlargest = {MODULE}:PeekingSelector\n")
    with pytest.raises(ValueError, match="claimed by several installed plugins"):
        make_selector("largest")


def test_a_plugin_runs_in_the_rgbd_planner(plugin):
    from tests.test_planner import SCENES
    from unveiler.perception.scenes import load_scene
    from unveiler.planner import RGBDPlanner

    scene = load_scene(SCENES[0])
    planner = RGBDPlanner("largest", f"{MODULE}:WiderExecutor", workspace=scene.workspace, executor_config={"variant": "clearance"})
    removal = planner.plan(scene.depth, scene.intrinsics, scene.camera_pose, scene.reference, tuple(scene.prior_world), scene.color)
    areas = removal.observation.masks.reshape(removal.observation.n_objects, -1).sum(axis=1)
    assert removal.index == int(np.argmax(areas)) and removal.decision.selection.info["plugin"] == "largest"


def test_labels_of_plugin_policies_parse_back_and_name_files(plugin):
    spec = PolicySpec.parse(f"{MODULE}:LargestSelector[bias=1]+wider[variant=sample]")
    assert (spec.selector, spec.selector_config, spec.executor) == (f"{MODULE}:LargestSelector", {"bias": 1}, "wider")
    assert PolicySpec.parse(spec.label) == spec
    assert "/" not in spec.path_name and ":" not in spec.path_name
    assert PolicySpec.parse("sre+fcn[collision_check=false]").path_name == "sre+fcn[collision_check=false]"


@pytest.mark.sim
def test_a_plugin_selector_runs_in_unveiler_eval(plugin, tmp_path):
    from unveiler.cli import main

    out = tmp_path / "eval"
    policies = ["largest+analytic", f"{MODULE}:LargestSelector[bias=1]+wider"]
    options = ["--conditions", "2-6-partial", "--episodes", "1", "--max-steps", "2", "--no-decomposition", "--no-overlays", "--out", str(out)]
    assert main(["eval", "--policies", *policies, *options]) == 0
    data = json.loads((out / "results.json").read_text())
    rows = {r["policy"]: r for r in data["rows"]}
    assert set(rows) == set(policies)
    for row in rows.values():  # a policy that failed to build would leave an episode without steps
        assert row["episodes"] == 1 and sum(row["outcomes"].values()) >= 1 and row["faults"] == 0


@pytest.mark.sim
def test_a_plugin_selector_runs_in_an_experiment_spec(plugin, tmp_path):
    from unveiler.cli import main

    out = tmp_path / "experiment"
    spec = tmp_path / "plugin.toml"
    spec.write_text(
        textwrap.dedent(
            f"""
            [experiment]
            name = "plugin"
            table = "main"
            episodes = 1
            max_steps = 2
            conditions = ["2-6-partial"]
            out = "{out.as_posix()}"

            [[methods]]
            name = "Largest (entry point)"
            policy = "largest+wider"

            [[methods]]
            name = "Largest (module:Class)"
            policy = "{MODULE}:LargestSelector+analytic"
            """
        )
    )
    assert main(["experiment", str(spec)]) == 0
    table = (out / "table.md").read_text()
    assert "Largest (entry point)" in table and "Largest (module:Class)" in table
    rows = {r["policy"]: r for r in json.loads((out / "results.json").read_text())["rows"]}
    assert set(rows) == {"largest+wider", f"{MODULE}:LargestSelector+analytic"}
    assert all(r["episodes"] == 1 and r["faults"] == 0 for r in rows.values())
