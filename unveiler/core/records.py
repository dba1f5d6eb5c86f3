"""Step and episode records with a lossless JSON round trip.

Records keep what an evaluation needs to recompute every metric (selection probabilities, the
oracle's acceptable set, the executed push-grasp, the outcome, timings); score maps are not
stored (a (16, H, W) array per step would dwarf the rest). Non-finite floats are written as the
strings "inf", "-inf" and "nan" so the files are strict JSON.
"""

from __future__ import annotations

import enum
import hashlib
import json
import math
import os
import secrets
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from unveiler.core.types import ExecutionPlan, Observation, Outcome, PushGrasp, Selection, Timings

SCHEMA_VERSION = 1


class RecordError(ValueError):
    """A record file or dictionary is malformed; the message names the field (and file)."""


def to_jsonable(value: Any) -> Any:
    """``value`` with numpy scalars and arrays turned into Python numbers and lists, tuples into
    lists and non-finite floats into "inf" / "-inf" / "nan"."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, enum.Enum):
        return to_jsonable(value.value)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        number = float(value)
        if math.isfinite(number):
            return number
        return "nan" if math.isnan(number) else ("inf" if number > 0 else "-inf")
    if value is None or isinstance(value, str):
        return value
    raise TypeError(f"cannot write {type(value).__name__} to JSON: {value!r}")


def _float_from_json(value: Any) -> float:
    if isinstance(value, str):
        if value not in ("inf", "-inf", "nan"):
            raise RecordError(f"expected a number or 'inf'/'-inf'/'nan', got {value!r}")
        return float(value)
    return float(value)


def _is_int(value: Any) -> bool:
    """A JSON integer (not a bool, not a float)."""
    return isinstance(value, int) and not isinstance(value, bool)


def _shown(value: Any) -> str:
    """``value``'s type and a short repr, for an error message."""
    text = repr(value)
    return f"{type(value).__name__} {text[:60]}{'...' if len(text) > 60 else ''}"


def _require(data: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in data:
        raise RecordError(f"{where}: missing key {key!r}")
    return data[key]


@dataclass(frozen=True)
class ObservationSummary:
    """The parts of an :class:`Observation` a record keeps (not the arrays)."""

    n_objects: int
    target_index: int | None
    target_prior_px: tuple[float, float]
    shape: tuple[int, int]

    @classmethod
    def of(cls, obs: Observation) -> ObservationSummary:
        return cls(obs.n_objects, obs.target_index, obs.target_prior_px, obs.shape)

    @property
    def target_visible(self) -> bool:
        return self.target_index is not None


def _selection_to_dict(selection: Selection) -> dict[str, Any]:
    return {
        "probs": to_jsonable(selection.probs),
        "index": selection.index,
        "scores": None if selection.scores is None else to_jsonable(selection.scores),
        "info": to_jsonable(selection.info),
    }


def _selection_from_dict(data: Mapping[str, Any]) -> Selection:
    scores = data.get("scores")
    return Selection(
        probs=np.array([_float_from_json(p) for p in _require(data, "probs", "selection")]),
        index=int(_require(data, "index", "selection")),
        scores=None if scores is None else np.array([_float_from_json(s) for s in scores]),
        info=data.get("info", {}),
    )


def _grasp_to_dict(grasp: PushGrasp | None) -> dict[str, Any] | None:
    if grasp is None:
        return None
    return {
        "position": list(grasp.position),
        "angle": grasp.angle,
        "aperture": grasp.aperture,
        "pixel": None if grasp.pixel is None else list(grasp.pixel),
        "rotation_bin": grasp.rotation_bin,
    }


def _grasp_from_dict(data: Mapping[str, Any] | None) -> PushGrasp | None:
    if data is None:
        return None
    pixel = data.get("pixel")
    return PushGrasp(
        position=tuple(_require(data, "position", "grasp")),
        angle=float(_require(data, "angle", "grasp")),
        aperture=float(_require(data, "aperture", "grasp")),
        pixel=None if pixel is None else (int(pixel[0]), int(pixel[1])),
        rotation_bin=data.get("rotation_bin"),
    )


@dataclass(frozen=True, eq=False)
class StepRecord:
    """One decision and what it led to.

    Attributes:
        step: 0-based step index in the episode.
        observation: summary of what the policy saw.
        selection: the selector's full answer.
        acceptable: the oracle's acceptable next removals (indices into the observation's
            masks), or None when no oracle labelled the step.
        plan: the executor's plan (score maps are not recorded).
        outcome: what the step ended in.
        timings: selector and executor wall time.
        info: JSON-serialisable extras from the environment (which objects moved, and how far).
    """

    step: int
    observation: ObservationSummary
    selection: Selection
    acceptable: tuple[int, ...] | None
    plan: ExecutionPlan
    outcome: Outcome
    timings: Timings
    info: Mapping[str, Any] = field(default_factory=dict)

    @property
    def selector_choice(self) -> int:
        """The selector's own pick: with a policy's fallback the executed index can differ,
        and the selector's choice is kept in ``selection.info["selected"]``."""
        return int(self.selection.info.get("selected", self.selection.index))

    @property
    def selection_correct(self) -> bool | None:
        """Whether the selector's own pick is in the oracle's acceptable set (None without
        labels, or when nothing visible is acceptable)."""
        if not self.acceptable:
            return None
        return self.selector_choice in self.acceptable

    @property
    def executed(self) -> bool:
        """Whether a push-grasp was carried out (not a step without a valid action or one the
        simulator failed on)."""
        return self.outcome not in (Outcome.NO_VALID_ACTION, Outcome.SIM_FAULT)

    @property
    def removed_selected(self) -> bool:
        """Whether the push-grasp lifted the executed object alone (the executor's success).
        Environments that do not say which mask was lifted (no ``info["grasped_mask"]``) are
        taken at their outcome; a lifted object that had no mask was not the selected one."""
        if not self.outcome.removed_an_object:
            return False
        if "grasped_mask" not in self.info:
            return True
        grasped = self.info["grasped_mask"]
        return grasped is not None and int(grasped) == self.selection.index

    def to_dict(self) -> dict[str, Any]:
        obs = self.observation
        return {
            "step": self.step,
            "observation": {
                "n_objects": obs.n_objects,
                "target_index": obs.target_index,
                "target_prior_px": list(obs.target_prior_px),
                "shape": list(obs.shape),
            },
            "selection": _selection_to_dict(self.selection),
            "acceptable": None if self.acceptable is None else list(self.acceptable),
            "plan": {"grasp": _grasp_to_dict(self.plan.grasp), "info": to_jsonable(self.plan.info)},
            "outcome": self.outcome.value,
            "timings": {"selector_s": self.timings.selector_s, "executor_s": self.timings.executor_s},
            "info": to_jsonable(self.info),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> StepRecord:
        try:
            obs = _require(data, "observation", "step")
            plan = _require(data, "plan", "step")
            timings = _require(data, "timings", "step")
            acceptable = data.get("acceptable")
            return cls(
                step=int(_require(data, "step", "step")),
                observation=ObservationSummary(
                    n_objects=int(obs["n_objects"]),
                    target_index=obs["target_index"],
                    target_prior_px=tuple(obs["target_prior_px"]),
                    shape=tuple(obs["shape"]),
                ),
                selection=_selection_from_dict(_require(data, "selection", "step")),
                acceptable=None if acceptable is None else tuple(int(i) for i in acceptable),
                plan=ExecutionPlan(grasp=_grasp_from_dict(plan.get("grasp")), info=plan.get("info", {})),
                outcome=Outcome(_require(data, "outcome", "step")),
                timings=Timings(float(timings["selector_s"]), float(timings["executor_s"])),
                info=data.get("info", {}),
            )
        except RecordError:
            raise
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise RecordError(f"malformed step record: {type(exc).__name__}: {exc}") from None


@dataclass(frozen=True, eq=False)
class EpisodeRecord:
    """One episode: its steps, how it ended, and what produced it.

    Attributes:
        episode_id: a name unique within an evaluation (e.g. the case file and seed).
        seed: the episode seed, when there is one.
        max_steps: the step cap the episode ran under.
        steps: the step records in order.
        error: a one-line description of a fault that ended the episode early (policy or
            simulator exception), or None.
        info: JSON-serialisable extras (scene spec, component names and configs).
    """

    episode_id: str
    seed: int | None
    max_steps: int
    steps: tuple[StepRecord, ...]
    error: str | None = None
    info: Mapping[str, Any] = field(default_factory=dict)

    @property
    def success(self) -> bool:
        """True when some step retrieved the target."""
        return any(s.outcome is Outcome.TARGET_RETRIEVED for s in self.steps)

    @property
    def n_steps(self) -> int:
        """Steps taken, the final grasp included."""
        return len(self.steps)

    @property
    def end_reason(self) -> str:
        """How the episode ended, derived from its fields (records store no separate reason):
        ``"target_retrieved"``; ``"error"`` (a fault: ``error`` is set); ``"step_cap"`` (the
        runner stopped at ``max_steps``, the truncation); else the outcome of the step on which
        the environment ended it (``"target_lost"``, ``"sim_fault"``, or another outcome where an
        environment ends episodes on its own), or ``"no_steps"``."""
        if self.success:
            return Outcome.TARGET_RETRIEVED.value
        if self.error is not None:
            return "error"
        if not self.steps:
            return "no_steps"
        last = self.steps[-1].outcome
        if last in (Outcome.TARGET_LOST, Outcome.SIM_FAULT) or self.n_steps < self.max_steps:
            return last.value
        return "step_cap"

    def at_cap(self, n: int) -> EpisodeRecord:
        """This episode as the runner would have recorded it under step cap ``n`` (``n`` <=
        ``max_steps``): the same episode, cut at its ``n``-th step.

        The runner's cap only stops its loop (:func:`unveiler.core.runner.run_episode` reads
        nothing after the ``n``-th step at cap ``n``), and the simulator and policies are
        deterministic for a case, so the first ``n`` steps of a run at a larger cap are the run
        at cap ``n``. The derived record keeps ``episode_id``, ``seed`` and ``info``, with
        ``max_steps = n`` and ``info["derived_from_max_steps"]`` = the cap it was run at (when
        ``n`` is smaller); its steps are the first ``n``; it succeeds only if the target was
        retrieved within them; ``error`` is kept only when the fault happened within them (a
        reset or policy fault before step ``n``, or a ``SIM_FAULT`` among the first ``n`` steps),
        so an episode cut by the cap ends as the runner ends one at its cap: no error,
        ``end_reason`` ``"step_cap"``. A derived record is a view: never store it in place
        of the run's own.

        Raises:
            ValueError: ``n`` is not an integer >= 1, or exceeds this record's own cap (its
                steps after ``max_steps`` were never run).
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"at_cap: the step cap must be an integer >= 1, got {n!r}")
        n = int(n)
        if n > self.max_steps:
            raise ValueError(f"at_cap({n}): episode {self.episode_id!r} was run at step cap {self.max_steps}; a larger cap cannot be derived from it")
        if n == self.max_steps:
            return self
        steps = self.steps[:n]
        error = self.error
        if error is not None and self.n_steps >= n:
            # The fault came after the n-th step (a policy fault at step n, an unreadable observation
            # after step n - 1), unless step n - 1 itself was the simulator fault that ended the run.
            within = self.n_steps == n and self.steps[-1].outcome is Outcome.SIM_FAULT
            error = error if within else None
        info = {**self.info, "derived_from_max_steps": int(self.info.get("derived_from_max_steps", self.max_steps))}
        return EpisodeRecord(episode_id=self.episode_id, seed=self.seed, max_steps=n, steps=steps, error=error, info=info)

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA_VERSION,
            "episode_id": self.episode_id,
            "seed": self.seed,
            "max_steps": self.max_steps,
            "error": self.error,
            "info": to_jsonable(self.info),
            "steps": [s.to_dict() for s in self.steps],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EpisodeRecord:
        if not isinstance(data, Mapping):
            raise RecordError(f"an episode record must be a JSON object, got {type(data).__name__}")
        schema = data.get("schema")
        if schema != SCHEMA_VERSION:
            raise RecordError(f"episode record schema {schema!r} is not the supported version {SCHEMA_VERSION}")
        episode_id = _require(data, "episode_id", "episode")
        if not isinstance(episode_id, str) or not episode_id:
            raise RecordError(f"episode: 'episode_id' must be a non-empty string, got {episode_id!r}")
        seed = data.get("seed")
        if seed is not None and not _is_int(seed):
            raise RecordError(f"episode {episode_id!r}: 'seed' must be an integer or null, got {seed!r}")
        max_steps = _require(data, "max_steps", "episode")
        if not _is_int(max_steps) or max_steps < 1:
            raise RecordError(f"episode {episode_id!r}: 'max_steps' must be an integer >= 1, got {max_steps!r}")
        steps = _require(data, "steps", "episode")
        if not isinstance(steps, list) or not all(isinstance(step, Mapping) for step in steps):
            raise RecordError(f"episode {episode_id!r}: 'steps' must be a list of step objects, got {_shown(steps)}")
        if len(steps) > max_steps:
            raise RecordError(f"episode {episode_id!r}: {len(steps)} steps exceed its step cap 'max_steps' = {max_steps}")
        error = data.get("error")
        if error is not None and not isinstance(error, str):
            raise RecordError(f"episode {episode_id!r}: 'error' must be a string or null, got {_shown(error)}")
        info = data.get("info", {})
        if not isinstance(info, Mapping):
            raise RecordError(f"episode {episode_id!r}: 'info' must be a JSON object, got {_shown(info)}")
        parsed = []
        for number, step in enumerate(steps):
            if not _is_int(step.get("step")) or step.get("step") != number:
                raise RecordError(f"episode {episode_id!r}, step {number}: 'step' must be the integer {number}, got {step.get('step')!r}")
            try:
                parsed.append(StepRecord.from_dict(step))
            except RecordError as exc:
                raise RecordError(f"episode {episode_id!r}, step {number}: {exc}") from None
            except Exception as exc:  # noqa: BLE001 - a value the typed constructors refuse, e.g. probabilities not summing to 1
                raise RecordError(f"episode {episode_id!r}, step {number}: {type(exc).__name__}: {exc}") from None
        return cls(episode_id=episode_id, seed=seed, max_steps=max_steps, steps=tuple(parsed), error=error, info=info)

    def to_json(self, indent: int | None = None) -> str:
        """The record as JSON with its :data:`DIGEST_KEY`: a record edited afterwards (an outcome
        flipped, a step removed) no longer matches it and is refused on load."""
        data = self.to_dict()
        data[DIGEST_KEY] = content_digest(data)
        return json.dumps(data, indent=indent, allow_nan=False)

    @classmethod
    def from_json(cls, text: str) -> EpisodeRecord:
        """Parse and validate a record; one carrying a digest must match it (records written
        before digests existed carry none and are taken as they are)."""
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise RecordError(f"episode record is not valid JSON: {exc}") from None
        if isinstance(data, dict) and DIGEST_KEY in data:
            expected = data.pop(DIGEST_KEY)
            if expected != content_digest(data):
                raise RecordError(f"episode {data.get('episode_id')!r}: its content does not match its {DIGEST_KEY} (edited after it was written)")
        return cls.from_dict(data)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the record as JSON atomically (a temporary file in the same folder, then rename)."""
        return write_text_atomic(path, self.to_json(indent=1))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> EpisodeRecord:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise RecordError(f"cannot read episode record {path}: {exc}") from None
        try:
            return cls.from_json(text)
        except RecordError as exc:
            raise RecordError(f"{path}: {exc}") from None


def _create_beside(path: Path) -> Path:
    """Create an empty, uniquely named temporary file in ``path``'s folder and return its path.
    ``O_EXCL`` with mode 0o666 (not :func:`tempfile.mkstemp`'s 0o600) so that the file, once it
    replaces ``path``, has the permissions a plain ``open(path, "w")`` would give it (the umask's)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        candidate = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
        try:
            os.close(os.open(candidate, flags, 0o666))
        except FileExistsError:  # another writer drew the same name: draw again
            continue
        return candidate
    raise FileExistsError(f"could not create a temporary file beside {path}")


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path to write the new contents of ``path`` to, for writers that need a path or
    an open file (safetensors, torch, numpy, matplotlib): a reader sees the old file or the whole
    new one, never a part.

    Yields an empty file beside ``path`` (same folder, so the rename cannot cross file systems,
    unique name ``.<name>.<random>.tmp`` so concurrent writers do not clash); when the block ends
    normally the file is flushed to disk and ``os.replace``-d onto ``path``; when it raises, the
    temporary file is removed and ``path`` is left as it was. Creates ``path``'s folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _create_beside(path)
    try:
        yield tmp
        with open(tmp, "rb+") as handle:  # the writer may have closed without fsync: flush before the rename
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


DIGEST_KEY = "sha256"
"""The key of a written record's content digest (:func:`content_digest`)."""


def content_digest(data: Mapping[str, Any]) -> str:
    """SHA-256 of a record's JSON content (keys sorted, compact, the digest itself left out): an
    integrity check against edits and damage, not a signature (whoever edits on purpose can
    recompute it)."""
    content = {k: v for k, v in data.items() if k != DIGEST_KEY}
    return hashlib.sha256(json.dumps(content, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")).hexdigest()


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` so that a reader sees the old file or the whole new one, never
    a part (:func:`atomic_path`)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


_PACKAGE_PARENT = Path(__file__).resolve().parents[2]  # the folder holding the unveiler package


def portable_path(path: str | os.PathLike[str]) -> str:
    """``path`` as a file meant to be shared (a committed report, a run's config) should name it:
    relative to the folder that holds the ``unveiler`` package when it lies there (the shipped
    ``unveiler/assets/cases``; in a source checkout, any path of the repository), else relative to
    the working directory when it lies under it, else as given (a path outside both)."""
    resolved = Path(path).resolve()
    for root in (_PACKAGE_PARENT, Path.cwd().resolve()):
        if resolved.is_relative_to(root):
            return resolved.relative_to(root).as_posix() or "."
    return str(path)


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """:func:`write_bytes_atomic` of UTF-8 text."""
    return write_bytes_atomic(path, text.encode("utf-8"))
