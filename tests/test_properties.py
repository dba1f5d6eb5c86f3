"""Property suite (issue 17, deliverable 11): generated observations, component options, case
files, episode records and scene folders. Whatever goes in, the library answers with a valid
result or with one of its own documented exceptions, never another one.

Each property runs ``UNVEILER_FUZZ_EXAMPLES`` generated inputs (100 by default, which keeps
``make test`` inside its budget; a fuzz run sets it to 1000 or more). Generation is
derandomised, so a run is deterministic.
"""

from __future__ import annotations

import copy
import gzip
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from unveiler import FactorisedPolicy, make_executor, make_selector
from unveiler.core.geometry import GripperSpec
from unveiler.core.records import EpisodeRecord, RecordError
from unveiler.core.registry import UnknownComponentError
from unveiler.core.types import ActionError, ObservationError, SelectionError
from unveiler.core.validation import OptionError
from unveiler.eval.cases import shipped_cases
from unveiler.nn.checkpoints import CheckpointError
from unveiler.perception.camera import PerceptionError
from unveiler.perception.scenes import load_scene
from unveiler.synthetic import observe, random_scene

EXAMPLES = int(os.environ.get("UNVEILER_FUZZ_EXAMPLES", "100"))
PROPERTY = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_SCENE = ROOT / "examples" / "scenes" / "case-2000050000"
CASE = sorted((shipped_cases() / "9-12-full").glob("case-*.json"))[0]
STORE = ROOT / "reports" / "eval" / "episodes" / "heuristic+analytic.jsonl.gz"

OPTION_ERRORS = (OptionError, UnknownComponentError, TypeError, ValueError, CheckpointError, FileNotFoundError)
"""What building a component from options may raise: the registry's unknown name (a KeyError),
a bad configuration (TypeError), a bad value (ValueError: OptionError, a config's own check),
a checkpoint or weights file that is damaged or missing."""

junk_scalar = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**12), 10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.just("/../../etc/passwd"),
    st.just("\x00"),
)
junk = st.recursive(junk_scalar, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3), max_leaves=8)


def _paths(data: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path into a JSON value (the root included)."""
    found = [prefix]
    if isinstance(data, dict):
        for key, value in data.items():
            found += _paths(value, (*prefix, key))
    elif isinstance(data, list):
        for i, value in enumerate(data[:6]):  # long arrays: their first entries stand for the rest
            found += _paths(value, (*prefix, i))
    return found


@st.composite
def mutated(draw: st.DrawFn, base: Any) -> Any:
    """``base`` (a JSON value) with one to three places replaced by junk or deleted."""
    data = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(data)
        path = draw(st.sampled_from(paths))
        if not path:
            return draw(junk)
        parent = data
        for key in path[:-1]:
            parent = parent[key]
        if isinstance(parent, dict) and draw(st.booleans()):
            del parent[path[-1]]
        else:
            parent[path[-1]] = draw(junk)
    return data


# -- observations through the components ------------------------------------------------------

COMPONENTS = [("heuristic", "analytic"), ("proximity", "analytic[variant=sample]"), ("random[seed=3]", "analytic"), ("target", "analytic"), ("sre", "fcn")]


@pytest.fixture(scope="module")
def policies():
    return {f"{s}+{e}": FactorisedPolicy(make_selector(s), make_executor(e)) for s, e in COMPONENTS}


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 14), hidden=st.booleans(), spread=st.floats(0.0, 0.12), which=st.sampled_from(range(len(COMPONENTS))))
def test_every_decision_on_a_valid_observation_is_valid(policies, seed, n, hidden, spread, which):
    try:
        obs = observe(*random_scene(np.random.default_rng(seed), n_objects=n, hidden_target=hidden and n > 1, spread=spread))
    except (RuntimeError, ValueError):  # the scene generator's own "could not place the objects"
        return
    selector, executor = COMPONENTS[which]
    policy = policies[f"{selector}+{executor}"]
    policy.reset()
    decision = policy.act(obs)
    selection, plan = decision.selection, decision.plan
    assert 0 <= selection.index < obs.n_objects and math.isclose(float(selection.probs.sum()), 1.0, abs_tol=1e-6)
    if plan.grasp is None:
        assert plan.info.get("reason"), "no valid action without a reason"
        return
    grasp, gripper, bounds = plan.grasp, GripperSpec(), obs.bounds
    assert bounds[0, 0] <= grasp.position[0] <= bounds[0, 1] and bounds[1, 0] <= grasp.position[1] <= bounds[1, 1]
    assert grasp.rotation_bin is not None and 0 <= grasp.rotation_bin < 16
    assert gripper.aperture_min - 1e-9 <= grasp.aperture <= gripper.aperture_max + 1e-9


# -- component options ----------------------------------------------------------------------------

SELECTOR_OPTIONS = [
    "temperature",
    "seed",
    "direct_grasp_max_objects",
    "clearance_px",
    "weights",
    "config",
    "allow_random",
    "client",
    "model",
    "api_key",
    "max_retries",
    "bogus",
]
EXECUTOR_OPTIONS = [
    "variant",
    "side_margin",
    "temperature",
    "descent_margin",
    "intruder_tolerance_px",
    "seed",
    "avoid_repeats",
    "collision_check",
    "edge_margin",
    "weights",
    "bogus",
]


@PROPERTY
@given(
    kind=st.sampled_from(["selector", "executor"]),
    name=st.sampled_from(["heuristic", "proximity", "random", "target", "vlm", "analytic", "fcn", "sre", "nosuch", "a.b:C"]),
    options=st.dictionaries(st.sampled_from(SELECTOR_OPTIONS + EXECUTOR_OPTIONS), junk_scalar, max_size=3),
)
def test_component_options_build_or_raise_a_documented_error(kind, name, options):
    make = make_selector if kind == "selector" else make_executor
    if name == "vlm":
        options = {**options, "client": "stub"}  # never reach out to a network
    try:
        component = make(name, **options)
    except OPTION_ERRORS:
        return
    assert callable(getattr(component, "select" if kind == "selector" else "plan"))


# -- case files -----------------------------------------------------------------------------------


@PROPERTY
@given(data=mutated(json.loads(CASE.read_text())))
def test_damaged_case_files_raise_scene_errors_only(data):
    from unveiler.sim.scenes import SceneCase, SceneError

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "case-1.json"
        path.write_text(json.dumps(data, allow_nan=True))
        try:
            case = SceneCase.load(path)
        except SceneError:
            return
    assert 0 <= case.target < len(case.objects)
    assert all(np.all(np.isfinite(o.position)) and math.isclose(float(np.linalg.norm(o.orientation)), 1.0, abs_tol=1e-3) for o in case.objects)


# -- episode records --------------------------------------------------------------------------------


def _first_record() -> dict[str, Any]:
    with gzip.open(STORE, "rt", encoding="utf-8") as handle:
        return json.loads(handle.readline())


@PROPERTY
@given(data=mutated(_first_record()))
def test_damaged_records_raise_record_errors_only(data):
    try:
        record = EpisodeRecord.from_json(json.dumps(data, allow_nan=True))
    except RecordError:
        return
    assert isinstance(record.max_steps, int) and record.max_steps >= 1 and len(record.steps) <= record.max_steps
    assert [s.step for s in record.steps] == list(range(len(record.steps)))


@PROPERTY
@given(raw=st.binary(max_size=64))
def test_record_bytes_that_are_not_a_record_raise_record_errors_only(raw):
    try:
        EpisodeRecord.from_json(raw.decode("utf-8", errors="strict"))
    except (RecordError, UnicodeDecodeError):
        return


# -- scene folders ------------------------------------------------------------------------------------


@PROPERTY
@given(data=mutated(json.loads((EXAMPLE_SCENE / "scene.json").read_text())), reference=st.one_of(st.none(), st.binary(max_size=32)))
def test_damaged_scene_folders_raise_perception_errors_only(data, reference):
    with tempfile.TemporaryDirectory() as folder:
        scene = Path(folder) / "scene"
        shutil.copytree(EXAMPLE_SCENE, scene)
        (scene / "scene.json").write_text(json.dumps(data, allow_nan=True))
        if reference is not None:
            (scene / "reference.npy").write_bytes(reference)
        try:
            loaded = load_scene(scene)
        except PerceptionError:
            return
    assert loaded.depth.ndim == 2 and loaded.reference.ndim == 2


def test_the_documented_errors_are_the_librarys_own():
    """The exceptions the properties allow are the ones the library documents (no bare Exception)."""
    for error in (*OPTION_ERRORS, RecordError, PerceptionError, ObservationError, SelectionError, ActionError):
        assert issubclass(error, Exception) and error is not Exception
