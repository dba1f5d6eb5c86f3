"""Is the decoder's success probability calibrated? (issue 19; ``unveiler calibration-report``)

The success head (:class:`~unveiler.executors.fcn.FCNConfig` ``success_head``) gives, per start
pixel and rotation, the logit that the push-grasp succeeds. Here it is read at each held-out
executed attempt's own start and rotation (:func:`~unveiler.training.imitation.predicted_success`)
and set against what the attempt did (:func:`~unveiler.training.imitation.success_label`).

- :func:`reliability`: equal-width bins over [0, 1]; per bin the attempts, the mean predicted
  probability (confidence) and the observed success rate (accuracy); the expected calibration
  error ECE = sum_b n_b / N |acc_b - conf_b|, the maximum MCE = max_b |acc_b - conf_b| (bins
  with attempts), the Brier score mean (p - y)^2, and the ROC AUC (how well the probability
  ranks successes above failures, whatever its scale).
- :func:`ece_interval`: a percentile bootstrap interval of the ECE over resampled attempts.
- :func:`plot_reliability`: the reliability diagram, one line per checkpoint, counts below.
- :func:`calibration_report`: all of it for decoder checkpoints on held-out scenes, written as
  ``calibration.json``, ``reliability.png`` and ``README.md``.

The pure functions need numpy (and matplotlib for the figure); torch is imported only by
:func:`calibration_report`, to run the decoders.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from unveiler.core.records import portable_path, to_jsonable, write_text_atomic
from unveiler.eval.figures import _pyplot, _save
from unveiler.eval.tables import fmt, markdown_table
from unveiler.training.data import Demonstration, load_demonstrations, split_by_scene

if TYPE_CHECKING:
    from unveiler.executors.fcn import FCNNetwork

EXPLORE_MODES = ("top", "sampled", "analytic", "teacher")
"""The ``explore`` values of executed examples, in the order the report lists them
(:mod:`unveiler.training.outcomes`; ``teacher``: a demonstration shard's success-filtered
steps). Other values found in the data follow, sorted."""

RESAMPLES = 1000
LEVEL = 0.95


@dataclass(frozen=True)
class Reliability:
    """Calibration of predicted probabilities against 0/1 outcomes over equal-width bins.

    Attributes:
        edges: (bins + 1,) bin edges over [0, 1]; bin b holds the probabilities p with
            ``b <= p * bins < b + 1`` (p = 1 in the last bin).
        counts: (bins,) attempts per bin.
        confidence: (bins,) mean predicted probability per bin, NaN for an empty bin.
        accuracy: (bins,) observed success rate per bin, NaN for an empty bin.
        ece: expected calibration error, sum_b n_b / n |accuracy_b - confidence_b|.
        mce: maximum calibration error over the bins with attempts.
        brier: mean squared difference between probability and outcome.
        auc: ROC AUC (the probability that a success gets a higher probability than a failure,
            ties counting half); NaN when only one class is present.
        base_rate: the share of successes.
        n: attempts.
    """

    edges: tuple[float, ...]
    counts: tuple[int, ...]
    confidence: tuple[float, ...]
    accuracy: tuple[float, ...]
    ece: float
    mce: float
    brier: float
    auc: float
    base_rate: float
    n: int

    @property
    def bins(self) -> int:
        return len(self.counts)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (NaN written as ``"nan"``, :func:`~unveiler.core.records.to_jsonable`)."""
        data: dict[str, Any] = to_jsonable(asdict(self))
        return data


def _checked_bins(bins: int) -> int:
    if isinstance(bins, bool) or not isinstance(bins, (int, np.integer)) or bins < 1:
        raise ValueError(f"bins must be an integer >= 1, got {bins!r}")
    return int(bins)


def _checked(probs: Any, labels: Any) -> tuple[np.ndarray, np.ndarray]:
    """``probs`` and ``labels`` as (N,) float64 arrays after checking them: both 1-D of the
    same length N >= 1, probabilities finite in [0, 1], labels 0 or 1 (or bool)."""
    try:
        p = np.asarray(probs, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"probs must be numbers, got {type(probs).__name__}") from None
    y_raw = np.asarray(labels)
    if p.ndim != 1 or y_raw.ndim != 1:
        raise ValueError(f"probs and labels must be 1-D, got shapes {p.shape} and {y_raw.shape}")
    if len(p) != len(y_raw):
        raise ValueError(f"probs and labels must have the same length, got {len(p)} and {len(y_raw)}")
    if len(p) == 0:
        raise ValueError("no attempts: probs and labels are empty")
    if not np.isfinite(p).all():
        raise ValueError(f"probs must be finite, got {int((~np.isfinite(p)).sum())} NaN or infinite value(s)")
    if p.min() < 0.0 or p.max() > 1.0:
        raise ValueError(f"probs must lie in [0, 1], got values in [{p.min()}, {p.max()}]")
    if y_raw.dtype != np.bool_ and not np.issubdtype(y_raw.dtype, np.number):
        raise ValueError(f"labels must be 0/1 or bool, got dtype {y_raw.dtype}")
    y = y_raw.astype(np.float64)
    bad = ~np.isin(y, (0.0, 1.0))
    if bad.any():
        raise ValueError(f"labels must be 0 or 1, got {y_raw[bad][:3].tolist()}")
    return p, y


def _bin_of(p: np.ndarray, bins: int) -> np.ndarray:
    """(N,) int64 bin of each probability: floor(p * bins), 1 in the last bin."""
    return np.minimum((p * bins).astype(np.int64), bins - 1)


def _auc(p: np.ndarray, y: np.ndarray) -> float:
    """ROC AUC by the rank-sum (Mann-Whitney) formula with average ranks for ties."""
    positives = int(y.sum())
    negatives = len(y) - positives
    if positives == 0 or negatives == 0:
        return math.nan
    _, inverse, counts = np.unique(p, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    ranks = (ends - (counts - 1) / 2.0)[inverse]  # 1-based average rank of each tie group
    return float((ranks[y == 1].sum() - positives * (positives + 1) / 2.0) / (positives * negatives))


def reliability(probs: Any, labels: Any, bins: int = 10) -> Reliability:
    """The :class:`Reliability` of predicted probabilities ``probs`` ((N,), in [0, 1]) against
    outcomes ``labels`` ((N,), 0/1) over ``bins`` equal-width bins; a ValueError names what is
    wrong with the input."""
    bins = _checked_bins(bins)
    p, y = _checked(probs, labels)
    n = len(p)
    index = _bin_of(p, bins)
    counts = np.bincount(index, minlength=bins)
    sum_p = np.bincount(index, weights=p, minlength=bins)
    sum_y = np.bincount(index, weights=y, minlength=bins)
    filled = counts > 0
    confidence = np.full(bins, np.nan)
    accuracy = np.full(bins, np.nan)
    confidence[filled] = sum_p[filled] / counts[filled]
    accuracy[filled] = sum_y[filled] / counts[filled]
    return Reliability(
        edges=tuple(k / bins for k in range(bins + 1)),  # k / bins: 0.3, not linspace's 0.30000000000000004
        counts=tuple(int(c) for c in counts),
        confidence=tuple(float(c) for c in confidence),
        accuracy=tuple(float(a) for a in accuracy),
        # n_b / n * |sum_y_b / n_b - sum_p_b / n_b| = |sum_y_b - sum_p_b| / n
        ece=float(np.abs(sum_y - sum_p).sum() / n),
        mce=float(np.abs(accuracy[filled] - confidence[filled]).max()),
        brier=float(np.mean((p - y) ** 2)),
        auc=_auc(p, y),
        base_rate=float(y.mean()),
        n=n,
    )


def ece_interval(probs: Any, labels: Any, bins: int, rng: np.random.Generator, resamples: int = RESAMPLES, level: float = LEVEL) -> tuple[float, float]:
    """Percentile bootstrap interval (``level``, e.g. 0.95) of the ECE of :func:`reliability`:
    ``resamples`` draws of N attempts with replacement from ``rng``, the bins kept fixed.

    Returns (low, high). A small N gives a wide interval, and the ECE's upward bias in sparse
    bins (noise alone makes |acc - conf| positive) shows in both ends."""
    bins = _checked_bins(bins)
    p, y = _checked(probs, labels)
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy Generator (np.random.default_rng(seed)), got {type(rng).__name__}")
    if isinstance(resamples, bool) or not isinstance(resamples, (int, np.integer)) or resamples < 1:
        raise ValueError(f"resamples must be an integer >= 1, got {resamples!r}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level!r}")
    n = len(p)
    index = _bin_of(p, bins)
    values = np.empty(resamples)
    chunk = max(1, 2_000_000 // n)  # resamples drawn at once: bounds the (chunk, N) index arrays
    for start in range(0, resamples, chunk):
        k = min(chunk, resamples - start)
        draw = rng.integers(0, n, size=(k, n))
        flat = (index[draw] + bins * np.arange(k)[:, None]).ravel()
        sum_p = np.bincount(flat, weights=p[draw].ravel(), minlength=k * bins).reshape(k, bins)
        sum_y = np.bincount(flat, weights=y[draw].ravel(), minlength=k * bins).reshape(k, bins)
        values[start : start + k] = np.abs(sum_y - sum_p).sum(axis=1) / n
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(values, [tail, 100.0 - tail])
    return float(low), float(high)


def plot_reliability(curves: Mapping[str, Reliability], path: str | os.PathLike[str]) -> Path:
    """The reliability diagram of ``curves`` (name -> :class:`Reliability`) as a PNG at
    ``path`` (written atomically): observed success rate against mean predicted probability
    per non-empty bin, one line per curve, the diagonal a perfectly calibrated predictor; below,
    the attempts per bin."""
    if not curves:
        raise ValueError("plot_reliability needs at least one curve")
    plt = _pyplot()
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6, 6.5), sharex=True, gridspec_kw={"height_ratios": (3, 1)})
    top.plot([0, 1], [0, 1], linestyle="--", color="0.5", linewidth=1, label="perfectly calibrated")
    for k, (name, curve) in enumerate(curves.items()):
        conf, acc = np.asarray(curve.confidence), np.asarray(curve.accuracy)
        filled = np.asarray(curve.counts) > 0
        top.plot(conf[filled], acc[filled], marker="o", color=f"C{k}", label=f"{name} (ECE {curve.ece:.3f}, n={curve.n})")
        bottom.stairs(curve.counts, curve.edges, color=f"C{k}", linewidth=1.5)
    top.set_xlim(0, 1)
    top.set_ylim(0, 1)
    top.set_ylabel("observed success rate")
    top.set_title("success head reliability (held-out executed attempts)", fontsize=10)
    top.grid(alpha=0.3)
    top.legend(fontsize=7, loc="upper left")
    bottom.set_xlabel("predicted success probability")
    bottom.set_ylabel("attempts")
    bottom.grid(alpha=0.3)
    return _save(fig, Path(path))


# -- the report --------------------------------------------------------------------------------


def load_success_decoder(weights: str) -> FCNNetwork:
    """The decoder network of checkpoint ``weights`` (a path, or a bare name of a shipped
    file), built from the configuration in its metadata and in eval mode. A checkpoint of
    another component or without a success head is a ValueError naming the file."""
    from unveiler.core.geometry import GRIPPERS
    from unveiler.executors.fcn import KIND, LEGACY_FIELDS, FCNConfig, FCNExecutor, default_weights
    from unveiler.nn.checkpoints import checkpoint_path, read_metadata

    path = checkpoint_path(weights, default_weights())
    metadata = read_metadata(path)
    if metadata.get("kind") != KIND:
        raise ValueError(f"{path} holds a {metadata.get('kind')!r} checkpoint, not a decoder ({KIND!r})")
    saved = {**LEGACY_FIELDS, **metadata.get("config", {})}
    if not saved.get("success_head"):
        raise ValueError(f"{path}: the decoder has no success head (train it on executed outcomes with --model-opt success_head=true)")
    if "channels" in saved:
        saved["channels"] = tuple(saved["channels"])
    try:
        config = FCNConfig(**saved)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: its configuration does not build a decoder ({exc})") from None
    # The head does not depend on the aperture scaling: the checkpoint's own gripper, or none checked.
    gripper = GRIPPERS.get(str(metadata.get("gripper", "compact")))
    network = FCNExecutor(weights=str(path), config=config, gripper=gripper, gripper_check=False).network
    network.eval()
    return network


def _trained_scenes(run: str | os.PathLike[str], loaded: Mapping[Path, list[Demonstration]]) -> tuple[set[int], set[int], dict[str, Any]]:
    """The episode seeds a training run trained on and those it validated on, reproduced from
    its ``train_config.json`` (``data``, ``val_fraction``, ``seed``) with
    :func:`~unveiler.training.data.split_by_scene` over the run's own data folders (``loaded``
    reuses folders already read, keyed by resolved path), and what the JSON records of it."""
    config_path = Path(run) / "train_config.json"
    if not config_path.is_file():
        raise ValueError(f"--split-like {run}: no train_config.json there (name a training run folder)")
    try:
        config = json.loads(config_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{config_path} is unreadable ({exc})") from None
    missing = [key for key in ("data", "val_fraction", "seed") if key not in config]
    if missing:
        raise ValueError(f"{config_path} lacks {missing} (needed to reproduce the run's split)")
    demos: list[Demonstration] = []
    for folder in config["data"]:
        key = Path(folder).resolve()
        if key not in loaded and not key.is_dir():
            raise ValueError(
                f"{config_path} names the data folder {folder!r}, which is not here (run the report from the folder "
                "the training ran in): without the run's data its split cannot be reproduced"
            )
        demos.extend(loaded[key] if key in loaded else load_demonstrations(key))
    train, val = split_by_scene(demos, float(config["val_fraction"]), int(config["seed"]))
    record = {"run": portable_path(run), "run_data": [str(f) for f in config["data"]], "val_fraction": config["val_fraction"], "seed": config["seed"]}
    return {d.seed for d in train}, {d.seed for d in val}, record


def _group_order(values: Sequence[str], known: Sequence[str]) -> list[str]:
    present = set(values)
    return [v for v in known if v in present] + sorted(present - set(known))


def _summary(p: np.ndarray, y: np.ndarray, bins: int, seed: int) -> dict[str, Any]:
    """:func:`reliability` and its ECE interval; each interval draws from a fresh generator of
    ``seed``, so that a group's interval does not depend on which groups came before it."""
    curve = reliability(p, y, bins)
    low, high = ece_interval(p, y, bins, np.random.default_rng(seed))
    return {**curve.to_dict(), "ece_ci": [low, high]}


def calibration_report(
    weights: Sequence[str], data: Sequence[str], out: str | os.PathLike[str], split_like: str | None, bins: int = 10, seed: int = 0, command: str = ""
) -> dict[str, Any]:
    """Calibration of each decoder checkpoint's success head on held-out executed attempts.

    Args:
        weights: decoder checkpoints with a success head (:func:`load_success_decoder`).
        data: folders of executed examples (``unveiler collect-outcomes``; demonstration folders
            work too, their steps all successes with ``explore`` "teacher").
        out: the folder written: ``calibration.json``, ``reliability.png``, ``README.md``.
        split_like: a training run folder: only attempts on scenes (episode seeds) that run did
            not train on are kept, its split reproduced from its ``train_config.json`` over its
            own data folders (the same validation scenes whichever of its folders ``data``
            names; scenes outside its data are held out too). None: every attempt (for
            collections on the validation seed split).
        bins: equal-width probability bins.
        seed: the bootstrap's seed.
        command: the command line, written at the top of the README.

    Returns:
        What ``calibration.json`` holds: per checkpoint the numbers overall, per ``explore``
        mode and (with several data folders) per folder, each with its ECE interval.
    """
    from unveiler.training.imitation import predicted_success, success_label

    bins = _checked_bins(bins)
    if not weights:
        raise ValueError("name at least one decoder checkpoint (--weights)")
    if not data:
        raise ValueError("name at least one folder of executed examples (--data)")
    repeated = sorted({str(f) for f in data if sum(Path(g).resolve() == Path(f).resolve() for g in data) > 1})
    if repeated:
        raise ValueError(f"data folders named more than once: {repeated}")
    networks = {portable_path(w): load_success_decoder(w) for w in weights}
    loaded = {Path(folder).resolve(): load_demonstrations(folder) for folder in data}
    folders = [portable_path(folder) for folder in data]
    examples = [(d, name) for name, key in zip(folders, loaded) for d in loaded[key]]
    split: dict[str, Any] = {"kind": "all", "scenes": len({d.seed for d, _ in examples})}
    kept = examples
    if split_like is not None:
        trained, validated, record = _trained_scenes(split_like, loaded)
        kept = [(d, name) for d, name in examples if d.seed not in trained]
        scenes = {d.seed for d, _ in kept}
        split = {"kind": "held out from run", **record, "scenes": len(scenes), "scenes_in_run_validation": len(scenes & validated)}
        if not kept:
            raise ValueError(f"every example in {folders} is on a scene the run {split_like} trained on: nothing is held out")
    report: dict[str, Any] = {
        "schema": 1,
        "command": command,
        "data": folders,
        "split": split,
        "examples": {"loaded": len(examples), "held_out": len(kept)},
        "bins": bins,
        "bootstrap": {"resamples": RESAMPLES, "level": LEVEL, "seed": seed},
        "checkpoints": {},
    }
    curves: dict[str, Reliability] = {}
    for name, network in networks.items():
        condition = network.config.condition
        labelled = [(d, folder, label) for d, folder in kept if (label := success_label(d, condition)) is not None]
        if not labelled:
            raise ValueError(f"{name}: none of the {len(kept)} held-out examples was executed (all are unlabelled DAgger steps)")
        p = predicted_success(network, [d for d, _, _ in labelled])
        y = np.array([float(label) for _, _, label in labelled])
        modes = np.array([d.explore for d, _, _ in labelled])
        sources = np.array([folder for _, folder, _ in labelled])
        entry: dict[str, Any] = {
            "condition": condition,
            "unlabelled_dropped": len(kept) - len(labelled),
            "overall": _summary(p, y, bins, seed),
            "by_explore": {m: _summary(p[modes == m], y[modes == m], bins, seed) for m in _group_order(modes.tolist(), EXPLORE_MODES)},
        }
        if len(folders) > 1:
            entry["by_data"] = {f: _summary(p[sources == f], y[sources == f], bins, seed) for f in _group_order(sources.tolist(), folders)}
        report["checkpoints"][name] = entry
        curves[name] = reliability(p, y, bins)
    out = Path(out)
    plot_reliability(curves, out / "reliability.png")
    write_text_atomic(out / "calibration.json", json.dumps(to_jsonable(report), indent=1))
    write_text_atomic(out / "README.md", markdown(report))
    return report


def _number(value: Any, digits: int = 3) -> str:
    """A JSON number (``"nan"`` as written by to_jsonable) with ``digits`` decimals, ``-`` for NaN."""
    return fmt(float(value), digits)


def _summary_row(group: str, s: Mapping[str, Any]) -> list[str]:
    low, high = s["ece_ci"]
    return [
        group,
        f"{s['n']:,}",
        _number(s["base_rate"]),
        f"{_number(s['ece'])} [{_number(low)}, {_number(high)}]",
        _number(s["mce"]),
        _number(s["brier"]),
        _number(s["auc"]),
    ]


def markdown(report: Mapping[str, Any]) -> str:
    """The README of a :func:`calibration_report`: how it was measured, then per checkpoint the
    summary table (overall, per explore mode, per data folder) and the per-bin rows."""
    split = report["split"]
    if split["kind"] == "all":
        where = f"every example of the data folders ({split['scenes']} scenes; meant for collections on the validation seed split)"
    else:
        where = (
            f"the scenes (episode seeds) the training run `{split['run']}` did not train on: its split reproduced with "
            f"val_fraction={split['val_fraction']}, seed={split['seed']} over its data ({', '.join(f'`{f}`' for f in split['run_data'])}); "
            f"{split['scenes']} held-out scenes, {split['scenes_in_run_validation']} of them its validation scenes"
        )
    boot = report["bootstrap"]
    lines = [
        "# Success-head calibration on held-out executed attempts",
        "",
        "Produced by:",
        "",
        "```",
        report["command"] or "(no command line recorded)",
        "```",
        "",
        f"Data: {', '.join(f'`{f}`' for f in report['data'])} ({report['examples']['loaded']:,} examples, {report['examples']['held_out']:,} held out).",
        f"Held out: {where}.",
        "",
        "Each attempt's predicted probability is the success head's sigmoid at its own executed rotation and start pixel; its label is "
        "whether it succeeded (condition `object`: lifted the named object alone; `target`: lifted alone an object that had to go). "
        "Examples never executed (DAgger labels) are left out. "
        f"{report['bins']} equal-width bins over [0, 1]: ECE = sum_b n_b/N |observed_b - predicted_b|, MCE the largest gap of a bin with "
        f"attempts, Brier the mean squared error of the probability, AUC the ROC area (- with one class only). "
        f"ECE interval: {boot['level']:.0%} percentile bootstrap, {boot['resamples']} resamples of the attempts (seed {boot['seed']}).",
        "",
        "![reliability diagram](reliability.png)",
        "",
    ]
    header = ["group", "n", "base rate", f"ECE [{boot['level']:.0%} CI]", "MCE", "Brier", "AUC"]
    align = ["left"] + ["right"] * 6
    for name, entry in report["checkpoints"].items():
        rows = [_summary_row("all", entry["overall"])]
        rows += [_summary_row(f"explore: {mode}", s) for mode, s in entry["by_explore"].items()]
        rows += [_summary_row(f"data: {folder}", s) for folder, s in entry.get("by_data", {}).items()]
        overall = entry["overall"]
        edges = overall["edges"]
        bin_rows = [
            [
                f"[{edges[b]:.2f}, {edges[b + 1]:.2f}{']' if b == len(overall['counts']) - 1 else ')'}",
                f"{overall['counts'][b]:,}",
                _number(overall["confidence"][b]),
                _number(overall["accuracy"][b]),
                _number(float(overall["accuracy"][b]) - float(overall["confidence"][b])),
            ]
            for b in range(len(overall["counts"]))
        ]
        lines += [
            f"## `{name}`",
            "",
            f"Condition `{entry['condition']}`; {entry['unlabelled_dropped']:,} unlabelled example(s) left out.",
            "",
            markdown_table(header, rows, align),
            "Per bin (all attempts; gap = observed - predicted):",
            "",
            markdown_table(["predicted in", "attempts", "mean predicted", "observed rate", "gap"], bin_rows, ["left"] + ["right"] * 4),
        ]
    return "\n".join(lines)


def planner_calibration(
    stores: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str], bins: int = 10, seed: int = 0, command: str = ""
) -> dict[str, Any]:
    """Calibration of the probability the planner acted on: every executed step of the episode
    records in ``stores`` (``<eval out>/episodes/<policy>.jsonl.gz``) whose plan carries
    ``success_probability`` (a decoder with a success head, at the start it chose), against
    whether that push-grasp lifted the object it was planned for alone
    (:attr:`~unveiler.core.records.StepRecord.removed_selected`). Unlike
    :func:`calibration_report` this is the probability the joint decision compares, read at the
    ranking map's argmax with the network's own aperture, on the cases the records were played
    on. One group per store and per condition. Writes ``planner.json``, ``planner.png`` and
    ``planner.md`` under ``out``; returns the JSON."""
    from unveiler.core.episode_store import EpisodeStore

    bins = _checked_bins(bins)
    groups: dict[str, tuple[list[float], list[float]]] = {}
    for store in stores:
        path = Path(store)
        if not path.is_file():
            raise FileNotFoundError(f"no episode store at {path}")
        for record in EpisodeStore(path).read():
            policy = str(record.info.get("policy", path.name))
            condition = str(record.info.get("condition", "?"))
            for step in record.steps:
                probability = step.plan.info.get("success_probability")
                if not step.executed or probability is None:
                    continue
                for key in (policy, f"{policy} @ {condition}"):
                    probs, labels = groups.setdefault(key, ([], []))
                    probs.append(float(probability))
                    labels.append(float(step.removed_selected))
    if not groups:
        raise ValueError(f"no executed step of {[str(s) for s in stores]} carries a success_probability (a decoder with a success head)")
    summaries = {key: _summary(np.array(p), np.array(y), bins, seed) for key, (p, y) in groups.items()}
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    report = {"command": command, "stores": [str(s) for s in stores], "bins": bins, "groups": summaries}
    write_text_atomic(folder / "planner.json", json.dumps(to_jsonable(report), indent=1))
    overall = {key: reliability(np.array(p), np.array(y), bins) for key, (p, y) in groups.items() if " @ " not in key}
    plot_reliability(overall, folder / "planner.png")
    header = ["group", "steps", "success rate", "ECE [95% CI]", "MCE", "Brier", "AUC"]
    lines = [
        "# Calibration of the planner's own success predictions",
        "",
        "Produced by:",
        "",
        "```",
        command or "unveiler.eval.calibration.planner_calibration(...)",
        "```",
        "",
        "Every executed push-grasp of the episode records below whose plan carried the decoder's "
        "`success_probability` (read at the start the planner chose, with the aperture it predicted), "
        "labelled by whether it lifted the object it was planned for alone. "
        f"{bins} equal-width bins; ECE interval: 95 % percentile bootstrap over the steps (seed {seed}).",
        "",
        *[f"- `{s}`" for s in stores],
        "",
        "![reliability diagram](planner.png)",
        "",
        markdown_table(header, [_summary_row(key, summaries[key]) for key in sorted(summaries)]),
        "",
    ]
    write_text_atomic(folder / "planner.md", "\n".join(lines))
    return report
