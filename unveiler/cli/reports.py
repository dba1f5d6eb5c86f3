"""``segmentation-report`` (segmenters on rendered cases or exported scenes), ``eval-selection``
(selectors on labelled RGB-D scenes, the paper's Table IV), ``selection-report`` (held-out
selection accuracy on demonstrations), ``benchmark-report`` (the tiers' experiment grids
beside the paper's Table II, with the paper's orderings tested) and ``calibration-report``
(the decoder's success head on held-out executed attempts, issue 19)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

from unveiler.cli.common import Command, ConfigurationError, add_cases_flag, add_conditions_flag, conditions

if TYPE_CHECKING:
    from unveiler.core.protocols import Selector


def _selectors(texts: list[str], command: str, options: dict[str, dict[str, Any]] | None = None) -> dict[str, Selector]:
    """The selectors named on the command line (``name[key=value]``), keyed by that text;
    ``options`` adds keyword options to the plain names it lists (e.g. the sre's weights)."""
    from unveiler.core.registry import make_selector

    try:
        return {text: make_selector(text, **(options or {}).get(text, {})) for text in texts}
    except (ValueError, TypeError, KeyError, ImportError) as exc:
        raise SystemExit(f"{command}: {exc.args[0] if isinstance(exc, KeyError) and exc.args else exc}") from None


def _segmentation_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.perception.segmentation import SEGMENTERS

    p.add_argument("--segmenters", nargs="+", choices=SEGMENTERS, default=["depth"], help="the segmenters to score (default: depth)")
    p.add_argument(
        "--scene-dirs",
        nargs="+",
        default=None,
        metavar="DIR",
        help="score on exported scene folders with truth labels (`unveiler export-scenes --views ...`; every folder below DIR holding a scene.json), "
        "grouped by view, instead of the simulator's rendered cases",
    )
    p.add_argument("--scenes", type=int, default=30, help="case files per condition (default 30; with --scene-dirs: all scenes)")
    add_conditions_flag(p)
    p.add_argument("--iou", type=float, default=0.5, help="IoU a match needs (default 0.5)")
    p.add_argument(
        "--segmenter-opt",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a field of the segmenter (one segmenter only), e.g. edge_step=0.015; repeatable",
    )
    p.add_argument(
        "--matcher-opt",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a field of TargetMatcher, e.g. pose_tolerance=0.5 or pose_min_score=None; repeatable",
    )
    p.add_argument(
        "--knock-over-target",
        action="store_true",
        help="rendered cases only: knock each target over first (a quarter turn, then the scene settles), its reference left upright",
    )
    add_cases_flag(p)
    p.add_argument("--out", default="reports/perception")


def segmentation_report(args: argparse.Namespace) -> int:
    """Mask precision and recall of segmenters on the simulator's rendered cases or on exported scene folders."""
    from pathlib import Path

    from unveiler.core.options import parse_options
    from unveiler.eval.segmentation import matcher_from_options, scene_segmentation_accuracy, segmentation_accuracy, write_segmentation_report
    from unveiler.nn.checkpoints import CheckpointError
    from unveiler.perception.segmentation import make_segmenter

    try:
        options = {k: v for pair in args.segmenter_opt for k, v in parse_options(pair, f"--segmenter-opt {pair}").items()}
        if options and len(args.segmenters) > 1:
            raise ValueError("--segmenter-opt applies to one segmenter: name one with --segmenters")
        segmenters = {name: make_segmenter(name, **options) for name in args.segmenters}
        matcher = matcher_from_options({k: v for pair in args.matcher_opt for k, v in parse_options(pair, f"--matcher-opt {pair}").items()})
        chosen = conditions(args.conditions)
    except (TypeError, ValueError, CheckpointError) as exc:
        raise SystemExit(f"segmentation-report: {exc}") from None
    results: dict[str, Any] = {}
    skipped: list[dict[str, str]] = []
    if args.scene_dirs and args.knock_over_target:
        raise SystemExit("segmentation-report: --knock-over-target knocks over a simulated target; it does not apply to exported --scene-dirs")
    if args.scene_dirs:
        folders = sorted({p.parent for d in args.scene_dirs for p in Path(d).rglob("scene.json")})
        if not folders:
            raise SystemExit(f"segmentation-report: no scene.json below {' '.join(args.scene_dirs)}")
        for name, segmenter in segmenters.items():
            results[name], skipped = scene_segmentation_accuracy(folders, segmenter, args.iou, matcher)  # the same folders fail for every segmenter
    else:
        for name, segmenter in segmenters.items():
            results[name] = segmentation_accuracy(segmenter, Path(args.cases), chosen, args.scenes, args.iou, matcher, knock_over=args.knock_over_target)
    report = write_segmentation_report(
        args.out,
        segmenters,
        results,
        args.iou,
        args.command_line,
        scenes=bool(args.scene_dirs),
        skipped=skipped,
        knock_over=args.knock_over_target,
        matcher=matcher,
    )
    print(report.read_text(encoding="utf-8"))
    print(f"Report: {report}")
    return 0


def _eval_selection_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenes", required=True, help="a folder of scene folders (each with a scene.json)")
    p.add_argument("--selector", nargs="+", default=["sre", "heuristic"], help="selectors, options in brackets, e.g. 'clip[model_dir=DIR]'")
    p.add_argument(
        "--segmenter",
        default=None,
        help="the segmenter of the perception path, options in brackets, e.g. 'learned[weights=FILE]' or depth (default: the shipped default)",
    )
    p.add_argument("--out", default="reports/real-path")


def eval_selection(args: argparse.Namespace) -> int:
    """Selection accuracy of selectors on labelled RGB-D scenes, by visible objects (Table IV)."""
    from unveiler.eval.scene_selection import markdown, scene_folders, selection_on_scenes, write_scene_selection_report

    try:
        folders = scene_folders(args.scenes)
    except FileNotFoundError as exc:
        raise SystemExit(f"eval-selection: {exc}") from None
    selectors = _selectors(args.selector, "eval-selection")
    segmenter = None
    if args.segmenter is not None:
        from unveiler.core.options import parse_component
        from unveiler.nn.checkpoints import CheckpointError
        from unveiler.perception.segmentation import make_segmenter

        try:
            name, options = parse_component(args.segmenter, f"--segmenter {args.segmenter}")
            segmenter = make_segmenter(name, **options)
        except (TypeError, ValueError, CheckpointError) as exc:
            raise SystemExit(f"eval-selection: --segmenter {args.segmenter}: {exc}") from None
    summary = selection_on_scenes(selectors, folders, segmenter)
    print(markdown(summary))
    print(f"Report: {write_scene_selection_report(args.out, summary, args.scenes, args.command_line)}")
    return 0


def _selection_report_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", nargs="+", required=True, help="demonstration folders from `unveiler collect`")
    p.add_argument("--selectors", nargs="+", default=["sre", "heuristic", "proximity"], help="selectors, options in brackets, e.g. 'sre[weights=FILE]'")
    p.add_argument("--sre-weights", default=None, help="the plain sre's weights (default: the shipped weights)")
    p.add_argument("--seed", type=int, default=0, help="the imitation split's seed")
    p.add_argument("--out", default="reports/learned")


def selection_report(args: argparse.Namespace) -> int:
    """Held-out selection accuracy of selectors, per density and occlusion."""
    from unveiler.eval.selection import held_out, markdown, selection_accuracy, write_selection_report

    selectors = _selectors(args.selectors, "selection-report", {"sre": {"weights": args.sre_weights}} if args.sre_weights else {})
    demos, levels = held_out(args.data, seed=args.seed)
    results = selection_accuracy(selectors, demos, levels)
    write_selection_report(args.out, results, len(demos), args.command_line)
    print(markdown(results))
    return 0


def _benchmark_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("specs", nargs="+", help="experiment specs already run, e.g. baselines/benchmark_compact.toml baselines/benchmark_household.toml")
    p.add_argument("--out", default="reports/baselines/benchmark.md", help="the markdown file to write")


def benchmark_report(args: argparse.Namespace) -> int:
    """The cross-tier benchmark report from the specs' stored episodes (runs nothing)."""
    from unveiler.core.records import write_text_atomic
    from unveiler.eval.benchmark import benchmark_report as report
    from unveiler.eval.experiments import ExperimentError

    try:
        text = report(args.specs, args.command_line)
    except (ExperimentError, FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"benchmark-report: {exc}") from None
    path = write_text_atomic(args.out, text)
    print(text)
    print(f"Report: {path}")
    return 0


def _calibration_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", nargs="+", required=True, help="decoder checkpoints with a success head (paths, or names of shipped files)")
    p.add_argument("--data", nargs="+", required=True, help="folders of executed examples from `unveiler collect-outcomes`")
    p.add_argument(
        "--split-like", default=None, metavar="RUN_DIR", help="a training run folder: keep only the scenes it did not train on (default: every example)"
    )
    p.add_argument("--bins", type=int, default=10, help="equal-width probability bins (default 10)")
    p.add_argument("--seed", type=int, default=0, help="the bootstrap's seed (default 0)")
    p.add_argument("--out", required=True, help="the folder written: calibration.json, reliability.png, README.md")


def calibration_report(args: argparse.Namespace) -> int:
    """Reliability diagram and calibration errors of the decoder's success head on held-out attempts."""
    from pathlib import Path

    from unveiler.eval.calibration import calibration_report as report

    try:
        result = report(args.weights, args.data, args.out, args.split_like, bins=args.bins, seed=args.seed, command=args.command_line)
    except (ValueError, FileNotFoundError) as exc:
        raise ConfigurationError(f"calibration-report: {exc}") from None
    for name, entry in result["checkpoints"].items():
        overall = entry["overall"]
        low, high = overall["ece_ci"]
        print(f"{name}: n={overall['n']} base rate {overall['base_rate']:.3f} ECE {overall['ece']:.3f} [{low:.3f}, {high:.3f}] Brier {overall['brier']:.3f}")
    print(f"Report: {Path(args.out) / 'README.md'}")
    return 0


def _planner_calibration_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--records", nargs="+", required=True, help="episode stores of an evaluation (<out>/episodes/<policy>.jsonl.gz)")
    p.add_argument("--bins", type=int, default=10, help="equal-width probability bins (default 10)")
    p.add_argument("--seed", type=int, default=0, help="the bootstrap's seed (default 0)")
    p.add_argument("--out", required=True, help="the folder written: planner.json, planner.png, planner.md")


def planner_calibration(args: argparse.Namespace) -> int:
    """Calibration of the success probability the planner acted on, from evaluation records."""
    from pathlib import Path

    from unveiler.eval.calibration import planner_calibration as report

    try:
        result = report(args.records, args.out, bins=args.bins, seed=args.seed, command=args.command_line)
    except (ValueError, FileNotFoundError) as exc:
        raise ConfigurationError(f"planner-calibration: {exc}") from None
    for name, entry in sorted(result["groups"].items()):
        low, high = entry["ece_ci"]
        print(f"{name}: n={entry['n']} success rate {entry['base_rate']:.3f} ECE {entry['ece']:.3f} [{low:.3f}, {high:.3f}] AUC {entry['auc']:.3f}")
    print(f"Report: {Path(args.out) / 'planner.md'}")
    return 0


def _compare_runs_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.perception.segmentation import MASK_SOURCES

    p.add_argument("a", help="an evaluation folder (the --out of unveiler eval or experiment)")
    p.add_argument("b", help="another evaluation folder with the same policies on the same cases")
    p.add_argument("--names", nargs=2, default=["A", "B"], metavar=("NAME_A", "NAME_B"), help="what to call the two runs in the table")
    p.add_argument(
        "--masks", nargs=2, default=["true", "true"], choices=MASK_SOURCES, metavar=("MASKS_A", "MASKS_B"), help="the mask source each run was played with"
    )
    p.add_argument("--max-steps", type=int, default=6, help="the step cap the runs are compared at (default 6)")
    p.add_argument("--gripper", default="compact", help="the gripper preset both were played with (default compact)")
    p.add_argument("--out", default=None, help="also write comparison.md and comparison.json into this folder")


def compare_runs_command(args: argparse.Namespace) -> int:
    """Two evaluation folders side by side with paired tests (e.g. true against segmented masks)."""
    import json
    from pathlib import Path

    from unveiler.core.records import write_text_atomic
    from unveiler.eval.compare_runs import compare_runs

    try:
        table, rows = compare_runs(args.a, args.b, args.max_steps, args.masks, args.names, args.gripper)
    except (FileNotFoundError, ValueError) as exc:
        raise ConfigurationError(str(exc)) from None
    text = (
        f"# {args.names[0]} against {args.names[1]}\n\nProduced by `{args.command_line}`: the records of `{args.a}` (masks {args.masks[0]!r}) and "
        f"`{args.b}` (masks {args.masks[1]!r}) at {args.max_steps} steps, paired by case (exact McNemar test on completion, 5 %).\n\n{table}\n"
    )
    print(text)
    if args.out:
        write_text_atomic(Path(args.out) / "comparison.md", text)
        write_text_atomic(Path(args.out) / "comparison.json", json.dumps({"command": args.command_line, "rows": rows}, indent=1))
    return 0


COMMANDS = (
    Command(
        "compare-runs",
        "two evaluation folders side by side with paired tests (e.g. true against segmented masks)",
        _compare_runs_arguments,
        compare_runs_command,
    ),
    Command(
        "segmentation-report",
        "mask precision and recall of segmenters on rendered cases or exported scene folders",
        _segmentation_arguments,
        segmentation_report,
    ),
    Command("eval-selection", "selection accuracy on labelled RGB-D scenes (the paper's Table IV)", _eval_selection_arguments, eval_selection),
    Command(
        "benchmark-report", "the tiers' experiment grids beside the paper's Table II, its orderings tested pair by pair", _benchmark_arguments, benchmark_report
    ),
    Command("selection-report", "held-out selection accuracy against the teacher and the oracle", _selection_report_arguments, selection_report),
    Command(
        "calibration-report",
        "reliability diagram and expected calibration error of the decoder's success head on held-out executed attempts",
        _calibration_arguments,
        calibration_report,
    ),
    Command(
        "planner-calibration",
        "calibration of the success probability the planner acted on, from evaluation records",
        _planner_calibration_arguments,
        planner_calibration,
    ),
)
