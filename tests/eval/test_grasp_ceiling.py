"""The grasp ceiling (``unveiler grasp-ceiling``): many push-grasps from one rebuilt state."""

import json
from dataclasses import asdict

import pytest

from unveiler.eval.cases import shipped_cases
from unveiler.eval.grasp_ceiling import CeilingConfig, _append_line, _stored, grasp_ceiling, summarise


def attempt(source, lifted, p=None, pixel=(50, 50), rotation_bin=0, aperture=0.06):
    """One attempt's record as ``unveiler.eval.grasp_ceiling`` stores it."""
    outcome = "target_retrieved" if lifted else "grasp_missed"
    return {
        "source": source,
        "outcome": outcome,
        "lifted": lifted,
        "success_probability": p,
        "rotation_bin": rotation_bin,
        "pixel": list(pixel),
        "aperture": aperture,
    }


def test_the_rates_and_best_of_count_states_and_attempts():
    fault = {"source": "sampled", "outcome": "sim_fault", "lifted": False}
    results = [
        {
            "named_is_target": True,
            "attempts": [attempt("top", False), attempt("sampled", True, 0.3), attempt("sampled", False, 0.9), attempt("analytic", False)],
        },
        {"named_is_target": False, "attempts": [attempt("top", False), attempt("sampled", False), attempt("sampled", False), fault, attempt("analytic", True)]},
        {"named_is_target": True, "attempts": [attempt("top", True), attempt("sampled", True, 0.5), attempt("sampled", True, 0.4), attempt("analytic", False)]},
        {"error": "SimulationFault: boom", "attempts": []},
        {
            "named_is_target": True,
            "useful": [0, 2],
            "attempts": [attempt("top", False)],
            "objects": [
                {**attempt("object", False), "index": 0},
                {**attempt("object", True), "index": 1},
                {"outcome": "no_valid_action", "lifted": False, "index": 2},
            ],
        },
        {"named_is_target": True, "no_valid_action": "nothing reaches it", "attempts": []},
    ]
    s = summarise(results)
    assert (s["cases"], s["probed"], s["errors"], s["named_is_target"], s["attempt_faults"]) == (6, 4, 1, 3, 1)
    assert (s["top"]["attempts"], s["top"]["lifted"]) == (4, 1)
    # Only the state probed object by object counts there: object 1 lifts, but it is of no use.
    assert (s["object"]["attempts"], s["object"]["lifted"]) == (2, 1)
    assert (s["some_object_lifts"]["lifted"], s["some_useful_object_lifts"]["lifted"], s["some_useful_object_lifts"]["states"]) == (1, 0, 1)
    assert (s["sampled"]["attempts"], s["sampled"]["lifted"], s["sampled"]["rate"]) == (6, 3, 0.5)
    assert (s["analytic"]["attempts"], s["analytic"]["lifted"]) == (3, 1)
    # The head rated the first state's missed sample above its lifted one; the second has no ratings.
    assert (s["sampled_best_rated"]["states"], s["sampled_best_rated"]["lifted"]) == (2, 1)
    # The second state is lifted only by an analytic draw: best of all, not best of the decoder's.
    assert (s["best_of_top_sampled"]["lifted"], s["best_of_all"]["lifted"], s["best_of_all"]["states"]) == (2, 3, 4)
    assert s["best_of_all"]["rate"] == 0.75


def test_stored_results_skip_a_torn_line_and_other_settings(tmp_path):
    config = CeilingConfig(samples=2, analytic=1)
    path = tmp_path / "cases.jsonl"
    _append_line(path, {"folder": "f", "name": "case-1", "config": asdict(config), "attempts": []})
    _append_line(path, {"folder": "f", "name": "case-2", "config": asdict(CeilingConfig(samples=3)), "attempts": []})
    _append_line(path, {"folder": "f", "name": "case-4", "config": asdict(config), "error": "SimulationFault: boom", "attempts": []})
    with path.open("a") as handle:
        handle.write('{"folder": "f", "name": "case-3", "conf')  # a stop mid-line
    assert list(_stored(path, config)) == [("f", "case-1")]  # another setting's and an error's case run again
    _append_line(path, {"folder": "f", "name": "case-3", "config": asdict(config), "attempts": []})  # the rerun
    assert list(_stored(path, config)) == [("f", "case-1"), ("f", "case-3")]
    assert _stored(tmp_path / "absent.jsonl", config) == {}


@pytest.mark.parametrize(
    "options,match",
    [({"samples": -1}, "samples"), ({"analytic": 1.5}, "analytic"), ({"temperature": 0.0}, "temperature"), ({"gripper": "big"}, "gripper")],
)
def test_bad_settings_are_named(options, match):
    with pytest.raises(ValueError, match=match):
        CeilingConfig(**options)


@pytest.mark.sim
def test_the_planners_attempt_is_the_one_an_evaluation_executes_and_a_rerun_resumes(tmp_path):
    from unveiler.core.policy_spec import PolicySpec
    from unveiler.core.runner import run_episode
    from unveiler.sim.env import ClutterEnv

    folder = tmp_path / "9-12-partial"
    folder.mkdir()
    case = shipped_cases() / "9-12-partial" / "case-2000040000.json"
    (folder / case.name).write_text(case.read_text())
    config = CeilingConfig(samples=2, analytic=1)
    summaries = grasp_ceiling([folder], tmp_path / "out", config, command="test")
    stored = [json.loads(line) for line in (tmp_path / "out" / "cases.jsonl").read_text().splitlines()]
    assert len(stored) == 1 and [a["source"] for a in stored[0]["attempts"]] == ["top", "sampled", "sampled", "analytic"]
    assert summaries["9-12-partial"]["probed"] == summaries["all"]["probed"] == 1
    # The planner's attempt is the first step of an episode of the same policy on the same case.
    env = ClutterEnv()
    try:
        policy = PolicySpec.parse(config.policy_label()).build(env)
        first = run_episode(policy, env, max_steps=1, options={"case": str(case)}).steps[0]
    finally:
        env.close()
    top = stored[0]["attempts"][0]
    grasp = first.plan.grasp
    assert (stored[0]["named"], top["rotation_bin"], tuple(top["pixel"]), top["outcome"]) == (
        first.selection.index,
        grasp.rotation_bin,
        tuple(grasp.pixel),
        first.outcome.value,
    )
    # Every object's own push-grasp: the named object's is the planner's.
    every = CeilingConfig(samples=0, analytic=0, every_object=True)
    grasp_ceiling([folder], tmp_path / "objects", every, command="test")
    (probed,) = [json.loads(line) for line in (tmp_path / "objects" / "cases.jsonl").read_text().splitlines()]
    assert [o["index"] for o in probed["objects"]] == list(range(probed["n_objects"]))
    named = probed["objects"][probed["named"]]
    assert (named["rotation_bin"], named["pixel"], named["outcome"]) == (top["rotation_bin"], top["pixel"], top["outcome"])
    assert probed["named"] in probed["useful"] or not probed["named_is_target"]
    # Nothing is run again for the same settings.
    grasp_ceiling([folder], tmp_path / "out", config, command="test")
    assert len((tmp_path / "out" / "cases.jsonl").read_text().splitlines()) == 1
    assert "| 9-12-partial | 1 (" in (tmp_path / "out" / "README.md").read_text()


def test_sample_offsets_compare_samples_ahead_along_the_push_and_wider_with_the_rest():
    from unveiler.eval.grasp_ceiling import sample_offsets

    # Bin 0 pushes along +x, which is +col; bin 4 along +y, which is -row (DESIGN).
    along_x = {
        "attempts": [
            attempt("top", False, pixel=(50, 50), rotation_bin=0, aperture=0.06),
            attempt("sampled", True, pixel=(50, 52), rotation_bin=0, aperture=0.06),  # ahead
            attempt("sampled", False, pixel=(50, 48), rotation_bin=0, aperture=0.07),  # behind, wider
            attempt("sampled", False, pixel=(53, 50), rotation_bin=0, aperture=0.06),  # beside
            attempt("sampled", True, pixel=(50, 60), rotation_bin=3, aperture=0.06),  # another bin: left out
        ]
    }
    along_y = {
        "attempts": [
            attempt("top", True, pixel=(50, 50), rotation_bin=4, aperture=0.06),
            attempt("sampled", True, pixel=(48, 50), rotation_bin=4, aperture=0.06),  # ahead
            attempt("sampled", False, pixel=(52, 50), rotation_bin=4, aperture=0.06),  # behind
        ]
    }
    only_top = {"attempts": [attempt("top", True, pixel=(50, 50), rotation_bin=0, aperture=0.06)]}
    effects = sample_offsets([along_x, along_y, only_top])
    assert effects["ahead"] == {"states": 2, "mean_difference": 1.0, "standard_error": 0.0}
    # Only the first state has samples on both sides of the aperture test: wider 0 of 1, the rest 1 of 2.
    assert effects["wider"]["states"] == 1 and effects["wider"]["mean_difference"] == -0.5 and effects["wider"]["standard_error"] is None
