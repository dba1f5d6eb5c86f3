"""The grasp ceiling's probes as outcome shards (``unveiler probe-outcomes``): many executed
push-grasps from one state, for the decoder's success head.

``unveiler grasp-ceiling`` (:mod:`unveiler.eval.grasp_ceiling`) executes up to 25 push-grasps
from the first state of each case (the planner's own, samples of the decoder's checked map,
the analytic planner's samples, and with ``--every-object`` the decoder's push-grasp for every
object), each from the state rebuilt from the case file, and stores their outcomes in its
``cases.jsonl``. An exploration episode (:mod:`unveiler.training.outcomes`) labels one start
per state; these label many starts of one state, so the success head sees which of a state's
starts lift and which do not.

Each record line names its case file; the state is rebuilt from it (the simulator is
deterministic on one machine, and a rebuilt state with another number of objects than the line
recorded is refused), and every attempt with a start (rotation bin, pixel, aperture) becomes
an example in the shard format of :mod:`unveiler.training.outcomes`: one
``episode-<case seed>.npz`` per case with every record's attempts of it, ``explore`` the
attempt's source (``top``, ``sampled``, ``analytic``, ``object``), ``label`` the object it was
meant for. A lifted object other than the named one is not recorded by the probe, so those
attempts keep ``grasped_mask`` -1 (result ``lifted_other``). Cases of evaluation-split seeds
are refused, as training refuses them. The folder's ``manifest.json`` names the records and the
counts; a shard an earlier run wrote from the same record files is kept (a stopped conversion
resumes), one from other record files is written again.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from unveiler.core.geometry import Workspace, bin_angle, gripper_for
from unveiler.core.records import to_jsonable, write_text_atomic
from unveiler.core.seeding import SPLIT_OFFSETS, SPLIT_SIZE
from unveiler.core.types import Decision, ExecutionPlan, Observation, Outcome, PushGrasp, Selection, Timings
from unveiler.training.demonstrations import attempt_result, pack_step, save_shard

SOURCES = ("top", "sampled", "analytic", "object")
"""The probe's attempt sources kept as examples (``explore`` of each row)."""


def read_probes(records: Sequence[str | os.PathLike[str]], gripper: str) -> dict[str, list[dict[str, Any]]]:
    """The record lines of ``records`` (``cases.jsonl`` files of ``unveiler grasp-ceiling``),
    grouped by the case file they name, in the order first met. A ValueError names a file and
    line that is not a probe record, or one probed with another gripper than ``gripper``."""
    by_case: dict[str, list[dict[str, Any]]] = {}
    for record in records:
        path = Path(record)
        if not path.is_file():
            raise FileNotFoundError(f"no grasp-ceiling record file {path}")
        for number, text in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            if not text.strip():
                continue
            try:
                line = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path} line {number} is not JSON ({exc.msg}): not a grasp-ceiling record") from None
            if isinstance(line, dict) and ("error" in line or "no_valid_action" in line):
                continue  # a state the probe could not run, or whose planner had no push-grasp: no attempts
            if not isinstance(line, dict) or not {"case", "named", "n_objects", "attempts"} <= set(line):
                raise ValueError(f"{path} line {number} lacks a grasp-ceiling record's case, named, n_objects and attempts")
            probed_with = (line.get("config") or {}).get("gripper", "compact")
            if probed_with != gripper:
                raise ValueError(f"{path} line {number} was probed with the {probed_with!r} gripper, not {gripper!r}")
            by_case.setdefault(str(line["case"]), []).append(line)
    return by_case


def _attempts(line: dict[str, Any]) -> list[tuple[dict[str, Any], int, str]]:
    """(attempt, the object it was meant for, source) of every attempt of one record line that
    was executed from a start (not a "no valid action" nor a simulator fault)."""
    named = int(line["named"])
    found = [(a, named, str(a.get("source", ""))) for a in line["attempts"]]
    found += [(a, int(a["index"]), "object") for a in line.get("objects", [])]
    return [
        (a, index, source)
        for a, index, source in found
        if source in SOURCES
        and a.get("pixel") is not None
        and a.get("rotation_bin") is not None
        and attempt_result(Outcome(a["outcome"]), index if a.get("lifted") else None, index) is not None
    ]


def pack_probe(obs: Observation, acceptable: Sequence[int], attempt: dict[str, Any], index: int, source: str, workspace: Workspace) -> dict[str, np.ndarray]:
    """One probe attempt (meant for object ``index`` of ``obs``) as shard arrays
    (:func:`~unveiler.training.demonstrations.pack_step` plus ``result``, ``grasped_mask`` and
    ``explore``)."""
    outcome = Outcome(attempt["outcome"])
    pixel = (int(attempt["pixel"][0]), int(attempt["pixel"][1]))
    k = int(attempt["rotation_bin"])
    x, y = workspace.pixel_to_world(pixel)
    grasp = PushGrasp((float(x), float(y)), bin_angle(k), float(attempt["aperture"]), pixel, k)
    probs = np.zeros(obs.n_objects)
    probs[index] = 1.0
    decision = Decision(Selection(probs, index), ExecutionPlan(grasp), Timings(0.0, 0.0))  # not timed: the probe planned it
    grasped = index if attempt.get("lifted") else None
    result = attempt_result(outcome, grasped, index)
    if result is None:
        raise ValueError(f"a probe attempt with outcome {outcome.value!r} executed nothing: not an example")
    arrays = pack_step(obs, decision, acceptable, outcome, 0)
    arrays["result"] = np.array(result)
    arrays["grasped_mask"] = np.array(-1 if grasped is None else grasped, dtype=np.int32)
    arrays["explore"] = np.array(source)
    return arrays


def _kept_results(shard: Path, records: list[str]) -> list[str] | None:
    """The results of a shard an earlier run wrote from the same record files, or None when
    there is none (or it came from other records: it is written again)."""
    if not shard.exists():
        return None
    with np.load(shard, allow_pickle=False) as data:
        if json.loads(str(data["meta"])).get("records") != records:
            return None
        return [str(v) for v in data["result"]] if "result" in data else []


def probe_outcomes(
    records: Sequence[str | os.PathLike[str]], folder: str | os.PathLike[str], gripper: str = "compact", progress: bool = True
) -> dict[str, Any]:
    """Convert (or resume converting) the probes of ``records`` into outcome shards in
    ``folder`` (module docstring); returns the manifest."""
    from tqdm import tqdm

    from unveiler.sim.env import ClutterEnv
    from unveiler.sim.scenes import SceneCase

    folder = Path(folder)
    names = [str(r) for r in records]
    by_case = read_probes(records, gripper)
    if not by_case:
        raise ValueError(f"no probe records in {', '.join(str(r) for r in records)}")
    folder.mkdir(parents=True, exist_ok=True)
    evaluation = SPLIT_OFFSETS["eval"]
    env = ClutterEnv(gripper=gripper_for(gripper))
    workspace = env.workspace
    results: Counter[str] = Counter()
    sources: Counter[str] = Counter()
    seeds = []
    try:
        for case_path, lines in tqdm(by_case.items(), desc="cases", unit="case", disable=not progress):
            case = SceneCase.load(case_path)
            seed = int(case.seed or 0)
            if evaluation <= seed < evaluation + SPLIT_SIZE:
                raise ValueError(f"{case_path} is an evaluation-split scene (seed {seed}): training must never see the shipped cases' scenes")
            seeds.append(seed)
            shard = folder / f"episode-{seed}.npz"
            kept = _kept_results(shard, names)
            if kept is not None:
                results.update(kept)
                continue
            env.reset(options={"case": case})
            obs = env.current_observation
            if obs is None:
                raise ValueError(f"{case_path}: no object is visible in the rebuilt first state")
            acceptable = env.acceptable_masks()
            rows = []
            for line in lines:
                if int(line["n_objects"]) != obs.n_objects:
                    raise ValueError(
                        f"{case_path}: the rebuilt first state shows {obs.n_objects} objects, the probe recorded {line['n_objects']} "
                        "(probed on another machine or another version of the case)"
                    )
                rows += [pack_probe(obs, acceptable, attempt, index, source, workspace) for attempt, index, source in _attempts(line)]
            meta = {"seed": seed, "case": case_path, "kept": len(rows), "records": names}
            save_shard(shard, rows, meta)
            results.update(str(r["result"]) for r in rows)
            sources.update(str(r["explore"]) for r in rows)
    finally:
        env.close()
    manifest = {
        "schema": 1,
        "kind": "outcomes",
        "source": "grasp-ceiling probes",
        "records": names,
        "config": {"gripper": gripper, "object_set": "from the cases"},
        "seeds": seeds,
        "episodes": len(seeds),
        "attempts": sum(results.values()),
        "results": dict(sorted(results.items())),
        "sources_this_run": dict(sorted(sources.items())),
    }
    write_text_atomic(folder / "manifest.json", json.dumps(to_jsonable(manifest), indent=1))
    return manifest
