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
attempts keep ``grasped_mask`` -1 (result ``lifted_other``). Every record repeats the planner's
own attempt (``top``) from the same state, so several records of one case give it once each:
the same start and outcome a few times, kept as executed. Cases of evaluation-split seeds are
refused, as training refuses them; the manifest counts the splits of the others (probes of
tuning cases make those cases training data: tune on other cases afterwards). The records and
the cases are checked before anything is written (a rebuilt state that differs from the probe's
stops the run at its case); the folder's ``manifest.json`` names the records and the
counts; a shard an earlier run wrote from the same record lines is kept (a stopped conversion
resumes), one from other lines is written again, and a folder of another collection is
refused.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from unveiler.core.geometry import N_ROTATIONS, Workspace, bin_angle, gripper_for
from unveiler.core.records import to_jsonable, write_text_atomic
from unveiler.core.seeding import split_of_seed
from unveiler.core.types import Decision, ExecutionPlan, Observation, Outcome, PushGrasp, Selection, Timings
from unveiler.training.demonstrations import attempt_result, pack_step, save_shard

SOURCES = ("top", "sampled", "analytic", "object")
"""The probe's attempt sources kept as examples (``explore`` of each row)."""
SOURCE = "grasp-ceiling probes"
"""The manifest's ``source``: what the folder holds (another collection's folder is refused)."""


def _checked_attempt(attempt: Any, where: str) -> None:
    """A ValueError naming ``where`` unless ``attempt`` is an executed probe attempt: a known
    outcome, a (row, col) pixel, a rotation bin in 0..15 and a positive aperture."""
    if not isinstance(attempt, dict):
        raise ValueError(f"{where}: an attempt must be an object, got {attempt!r}")
    known = {o.value for o in Outcome}
    if attempt.get("outcome") not in known:
        raise ValueError(f"{where}: outcome {attempt.get('outcome')!r} is none of {sorted(known)}")
    pixel, k, aperture = attempt.get("pixel"), attempt.get("rotation_bin"), attempt.get("aperture")
    if not (isinstance(pixel, list) and len(pixel) == 2 and all(isinstance(v, int) for v in pixel)):
        raise ValueError(f"{where}: pixel must be a (row, col) pair of integers, got {pixel!r}")
    if not (isinstance(k, int) and 0 <= k < N_ROTATIONS):
        raise ValueError(f"{where}: rotation_bin must be an integer in 0..{N_ROTATIONS - 1}, got {k!r}")
    if not (isinstance(aperture, (int, float)) and aperture > 0):
        raise ValueError(f"{where}: aperture must be positive metres, got {aperture!r}")


def _executed(line: dict[str, Any], where: str) -> list[tuple[dict[str, Any], int, str]]:
    """(attempt, the object it was meant for, source) of every attempt of one record line that
    was executed from a start (not a "no valid action" nor a simulator fault), each checked
    (:func:`_checked_attempt`, errors naming ``where``)."""
    named = int(line["named"])
    found = [(a, named, str(a.get("source", ""))) for a in line["attempts"]]
    for a in line.get("objects", []):
        if not isinstance(a, dict) or not isinstance(a.get("index"), int):
            raise ValueError(f"{where}: an every-object attempt needs the integer index of its object, got {a!r}")
        found.append((a, int(a["index"]), "object"))
    kept = []
    for a, index, source in found:
        if source not in SOURCES or not isinstance(a, dict) or a.get("pixel") is None or a.get("outcome") == Outcome.SIM_FAULT.value:
            continue  # no push-grasp was executed from a start
        _checked_attempt(a, where)
        if attempt_result(Outcome(a["outcome"]), index if a.get("lifted") else None, index) is not None:
            kept.append((a, index, source))
    return kept


def read_probes(records: Sequence[str | os.PathLike[str]], gripper: str) -> tuple[dict[str, list[dict[str, Any]]], int]:
    """The record lines of ``records`` (``cases.jsonl`` files of ``unveiler grasp-ceiling``),
    grouped by the case file they name in the order first met, each line with its executed
    attempts under ``"executed"``; and how many lines did not parse (a line cut short by a
    stop, which ``grasp-ceiling`` leaves and skips too). A ValueError names the file and line of
    a record that is not a probe's, an attempt that is not an executed one's, or a line probed
    with another gripper than ``gripper``."""
    by_case: dict[str, list[dict[str, Any]]] = {}
    torn = 0
    for record in records:
        path = Path(record)
        if not path.is_file():
            raise FileNotFoundError(f"no grasp-ceiling record file {path}")
        for number, text in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            if not text.strip():
                continue
            try:
                line = json.loads(text)
            except json.JSONDecodeError:
                torn += 1
                continue
            where = f"{path} line {number}"
            if isinstance(line, dict) and ("error" in line or "no_valid_action" in line):
                continue  # a state the probe could not run, or whose planner had no push-grasp: no attempts
            if not isinstance(line, dict) or not {"case", "named", "n_objects", "attempts"} <= set(line):
                raise ValueError(f"{where} lacks a grasp-ceiling record's case, named, n_objects and attempts")
            probed_with = (line.get("config") or {}).get("gripper", "compact")
            if probed_with != gripper:
                raise ValueError(f"{where} was probed with the {probed_with!r} gripper, not {gripper!r}")
            by_case.setdefault(str(line["case"]), []).append({**line, "executed": _executed(line, where)})
    return by_case, torn


def _case_seeds(by_case: dict[str, list[dict[str, Any]]]) -> dict[str, int]:
    """Each case file's scene seed, every case loaded before anything is written. A ValueError
    names a case that does not load, has no seed, is an evaluation-split scene (training must
    never see the shipped cases' scenes), or shares its seed (the shard's name) with another."""
    from unveiler.sim.scenes import SceneCase

    seeds: dict[str, int] = {}
    owner: dict[int, str] = {}
    for case_path in by_case:
        try:
            case = SceneCase.load(case_path)
        except (OSError, RuntimeError, ValueError) as exc:
            raise ValueError(
                f"{case_path}, named by the probe records, does not load ({exc}); run from the folder the probe's case paths are relative to"
            ) from None
        if case.seed is None:
            raise ValueError(f"{case_path} has no scene seed: its shard could not be named")
        seed = int(case.seed)
        if split_of_seed(seed) == "eval":
            raise ValueError(f"{case_path} is an evaluation-split scene (seed {seed}): training must never see the shipped cases' scenes")
        if seed in owner:
            raise ValueError(f"{case_path} and {owner[seed]} share the scene seed {seed}: name each case file one way in every record")
        seeds[case_path], owner[seed] = seed, case_path
    return seeds


def _lines_digest(lines: list[dict[str, Any]]) -> str:
    """SHA-256 of a case's record lines: a shard made from other lines is made again."""
    return hashlib.sha256(json.dumps([{k: v for k, v in line.items() if k != "executed"} for line in lines], sort_keys=True).encode("utf-8")).hexdigest()


def _check_folder(folder: Path, gripper: str) -> None:
    """A ValueError when ``folder`` holds another collection (an exploration, another gripper's
    probes): converting into it would overwrite its shards."""
    manifest = folder / "manifest.json"
    if not manifest.is_file():
        return
    previous = json.loads(manifest.read_text(encoding="utf-8"))
    if previous.get("source") != SOURCE:
        raise ValueError(f"{folder} holds another collection ({previous.get('kind', 'demonstrations')}), not {SOURCE}; use another folder")
    if (previous.get("config") or {}).get("gripper") != gripper:
        raise ValueError(f"{folder} holds probes of the {(previous.get('config') or {}).get('gripper')!r} gripper; use another folder for {gripper!r}")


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


def _kept_results(shard: Path, digest: str) -> list[str] | None:
    """The results of a shard an earlier run wrote from the same record lines (``digest``), or
    None when there is none or it came from other lines (it is written again)."""
    if not shard.exists():
        return None
    with np.load(shard, allow_pickle=False) as data:
        if json.loads(str(data["meta"])).get("lines_sha256") != digest:
            return None
        return [str(v) for v in data["result"]] if "result" in data else []


def probe_outcomes(
    records: Sequence[str | os.PathLike[str]], folder: str | os.PathLike[str], gripper: str = "compact", progress: bool = True
) -> dict[str, Any]:
    """Convert (or resume converting) the probes of ``records`` into outcome shards in
    ``folder`` (module docstring); returns the manifest."""
    from tqdm import tqdm

    from unveiler.sim.env import ClutterEnv

    folder = Path(folder)
    names = [str(r) for r in records]
    by_case, torn = read_probes(records, gripper)
    if not by_case:
        raise ValueError(f"no probe records in {', '.join(names)}")
    seeds = _case_seeds(by_case)
    _check_folder(folder, gripper)
    folder.mkdir(parents=True, exist_ok=True)
    env = ClutterEnv(gripper=gripper_for(gripper))
    workspace = env.workspace
    results: Counter[str] = Counter()
    sources: Counter[str] = Counter()
    try:
        for case_path, lines in tqdm(by_case.items(), desc="cases", unit="case", disable=not progress):
            seed, digest = seeds[case_path], _lines_digest(lines)
            shard = folder / f"episode-{seed}.npz"
            kept = _kept_results(shard, digest)
            if kept is not None:
                results.update(kept)
                continue
            env.reset(options={"case": case_path})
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
                rows += [pack_probe(obs, acceptable, attempt, index, source, workspace) for attempt, index, source in line["executed"]]
            save_shard(shard, rows, {"seed": seed, "case": case_path, "kept": len(rows), "records": names, "lines_sha256": digest})
            results.update(str(r["result"]) for r in rows)
            sources.update(str(r["explore"]) for r in rows)
    finally:
        env.close()
    splits = Counter(split_of_seed(seed) for seed in seeds.values())
    manifest = {
        "schema": 1,
        "kind": "outcomes",
        "source": SOURCE,
        "records": names,
        "config": {"gripper": gripper, "object_set": "from the cases"},
        "seeds": list(seeds.values()),
        "splits": dict(sorted(splits.items())),
        "episodes": len(seeds),
        "attempts": sum(results.values()),
        "results": dict(sorted(results.items())),
        "sources_this_run": dict(sorted(sources.items())),
        "torn_lines_skipped": torn,
    }
    write_text_atomic(folder / "manifest.json", json.dumps(to_jsonable(manifest), indent=1))
    return manifest
