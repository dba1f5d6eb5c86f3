"""The noisy selector, resuming a killed evaluation, a tiny report and the Ray backend."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.fakes import observation_from_boxes, square
from unveiler import make_selector
from unveiler.core.episode_store import EpisodeStore
from unveiler.core.policy_spec import PolicySpec
from unveiler.eval.cases import shipped_cases
from unveiler.eval.rollouts import Job, case_files, run_jobs

OBS = observation_from_boxes([square((20, 20)), square((50, 50)), square((70, 70)), square((80, 20))], target=0)


class AcceptableEnv:
    def __init__(self, acceptable):
        self.acceptable = list(acceptable)

    def acceptable_masks(self):
        return self.acceptable


def test_noisy_selector_injects_wrong_picks_at_its_rate():
    env = AcceptableEnv([1])
    base = make_selector("heuristic").select(OBS)
    assert make_selector("noisy", env=env, base="heuristic", rate=0.0).select(OBS).index == base.index
    always = make_selector("noisy", env=env, base="heuristic", rate=1.0, seed=3).select(OBS)
    assert always.index != 1 and always.info["injected"] and always.probs[always.index] == 1.0
    # Draws depend on (seed, observation) only: the same answer twice, and a rate near 0.5 over many seeds.
    picks = [make_selector("noisy", env=env, base="heuristic", rate=0.5, seed=s).select(OBS).info["injected"] for s in range(200)]
    assert 0.38 < np.mean(picks) < 0.62
    twice = [make_selector("noisy", env=env, base="heuristic", rate=0.5, seed=s).select(OBS) for s in (7, 7)]
    assert twice[0].index == twice[1].index and twice[0].info == twice[1].info
    # Nothing wrong to pick: the base choice stands.
    assert not make_selector("noisy", env=AcceptableEnv([0, 1, 2, 3]), base="heuristic", rate=1.0).select(OBS).info["injected"]
    with pytest.raises(ValueError, match="rate"):
        make_selector("noisy", env=env, base="heuristic", rate=1.5)
    with pytest.raises(TypeError, match="ClutterEnv"):
        make_selector("noisy", env=object(), base="heuristic", rate=0.1)


def _eval_command(out, episodes):
    return [
        sys.executable,
        "-m",
        "unveiler.cli",
        "eval",
        "--policies",
        "heuristic+analytic",
        "--conditions",
        "2-6-partial",
        "--episodes",
        str(episodes),
        "--max-steps",
        "3",
        "--no-decomposition",
        "--no-overlays",
        "--out",
        str(out),
    ]


@pytest.mark.sim
def test_a_killed_evaluation_resumes_losing_nothing(tmp_path):
    process = subprocess.Popen(_eval_command(tmp_path, 4), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    store = EpisodeStore(tmp_path / "episodes" / "heuristic+analytic.jsonl.gz")
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(store.read()) < 2 and process.poll() is None:
        time.sleep(0.1)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    finished = {r.episode_id: r.to_dict() for r in store.read()}
    assert finished and not list(store.path.parent.glob(".*.tmp"))  # every record in the store is whole
    assert subprocess.run(_eval_command(tmp_path, 4), capture_output=True).returncode == 0
    records = store.read()
    assert len(records) == 4 and store.scan().members == 1  # complete, and compacted
    assert all(r.to_dict() == finished[r.episode_id] for r in records if r.episode_id in finished)  # not re-run
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    assert rows[0]["episodes"] == 4


@pytest.mark.sim
def test_tiny_evaluation_writes_every_section(tmp_path, capsys):
    from unveiler.cli import main

    assert (
        main(
            [
                "eval",
                "--selector",
                "heuristic",
                "--executor",
                "analytic",
                "--conditions",
                "2-6-full",
                "--episodes",
                "2",
                "--max-steps",
                "3",
                "--delta-rates",
                "1.0",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    report = (tmp_path / "report.md").read_text()
    assert "--max-steps 3" in report.splitlines()[2] and "step cap (max steps) 3" in report
    for section in ("Table II", "Table III", "bound check", "Delta", "Table I", "Selection probabilities"):
        assert section in report
    assert len(list((tmp_path / "overlays").glob("*.png"))) == 1
    data = json.loads((tmp_path / "results.json").read_text())
    assert {r["policy"] for r in data["rows"]} == {"heuristic+analytic", "oracle+analytic", "noisy[base=oracle,rate=1.0,seed=0]+analytic"}


def _comparable(record):
    """A record without its wall-clock timings."""
    data = record.to_dict()
    for s in data["steps"]:
        s.pop("timings")
    return data


@pytest.mark.sim
def test_ray_backend_gives_the_local_results(tmp_path):
    pytest.importorskip("ray")
    policy = PolicySpec.parse("heuristic+analytic")
    cases = case_files(shipped_cases() / "6-9-full")[:2]
    local = run_jobs([Job(policy, c, tmp_path / "local.jsonl.gz", 3) for c in cases], workers=1, progress=False)
    remote = run_jobs([Job(policy, c, tmp_path / "ray.jsonl.gz", 3) for c in cases], workers=2, progress=False, backend="ray")
    assert [_comparable(r) for r in local] == [_comparable(r) for r in remote]
    # The driver wrote them, in the order the workers finished them (either case can end first).
    stored = sorted(EpisodeStore(tmp_path / "ray.jsonl.gz").read(), key=lambda r: r.episode_id)
    assert [_comparable(r) for r in stored] == sorted((_comparable(r) for r in remote), key=lambda d: d["episode_id"])
    with pytest.raises(ValueError, match="backend"):
        run_jobs([], backend="dask")
