"""``make-cases`` (evaluation case files), ``export-scenes`` (labelled RGB-D scene folders),
``collect`` (teacher demonstrations), ``collect-outcomes`` (executed push-grasps) and
``collect-segmentation`` (rendered scenes with instance labels for the learned segmenter)."""

from __future__ import annotations

import argparse
from pathlib import Path

from unveiler.cli.common import Command, ConfigurationError, add_cases_flag, add_conditions_flag, conditions, config_or_exit
from unveiler.cli.config_flags import add_dataclass_flags


def _make_cases_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.eval.cases import CASE_SPLITS, TIERS

    p.add_argument("--tier", choices=TIERS, default="compact", help="the object scale: compact (4-8 cm) or household (5-20 cm across)")
    p.add_argument("--out", default=None, help="default: the tier's shipped cases folder")
    p.add_argument("--per-condition", type=int, default=30, help="cases per condition; existing case files are kept")
    add_conditions_flag(p)
    p.add_argument("--object-set", default=None, help="default: the tier's unseen objects (unseen, household-unseen)")
    p.add_argument(
        "--split", choices=CASE_SPLITS, default="eval", help="seed split: eval (the shipped cases) or val (tuning cases, e.g. with --object-set seen)"
    )
    p.add_argument("--workers", type=int, default=1)


def make_cases(args: argparse.Namespace) -> int:
    """Generate the evaluation case files of the grid."""
    from unveiler.eval import cases

    out = args.out or str(cases.shipped_cases(args.tier))
    object_set = args.object_set or cases.tier_object_set(args.tier, "unseen")
    chosen = conditions(args.conditions)
    rates = cases.generate_grid_cases(out, args.per_condition, chosen, object_set=object_set, workers=args.workers, split=args.split)
    for name, rate in sorted(rates.items()):
        print(f"{name}: acceptance rate {rate:.2f} (scenes accepted / attempts)")
    for condition in chosen:
        failed = cases.failed_seeds(Path(out) / condition.name)
        if failed:
            print(f"{condition.name}: {len(failed)} seed(s) gave up, listed in {Path(out) / condition.name / cases.FAILED_SEEDS}")
    return 0


def _export_scenes_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--per-condition", type=int, default=10)
    add_conditions_flag(p, "2-6-partial")
    p.add_argument("--seed", type=int, default=0, help="the sensor noise's and the pose error's seed")
    add_cases_flag(p)
    p.add_argument("--out", required=True)
    p.add_argument("--elevation", type=float, default=None, help="the camera's elevation, degrees: 90 = top-down (the default), 30-75 oblique")
    p.add_argument(
        "--azimuth", type=float, default=None, help="where the camera stands, degrees counter-clockwise about +z from +x (default 0; no effect top-down)"
    )
    p.add_argument("--distance", type=float, default=None, help="the camera's distance from the table centre, metres (default 0.5)")
    p.add_argument(
        "--views",
        nargs="+",
        default=None,
        metavar="VIEW",
        help="several cameras, one folder each (OUT/VIEW/CASE) instead of --elevation/--azimuth/--distance: top (today's camera), "
        "oblique (45 degrees, 0.8 m) or oblique-E (elevation E degrees, 0.8 m), each with an optional -dM (distance, metres) and -aA "
        "(azimuth, degrees), e.g. --views top oblique-45 oblique-30-d1.0-a90",
    )
    p.add_argument(
        "--pose-error-deg",
        type=float,
        default=0.0,
        help="the written camera pose is off by this rotation, degrees (a rough calibration; the exact pose is kept too)",
    )
    p.add_argument("--pose-error-m", type=float, default=0.0, help="the written camera pose is off by this shift, metres")


def export_scenes(args: argparse.Namespace) -> int:
    """Write simulated scenes as labelled RGB-D scene folders through the sensor model."""
    from unveiler.eval.cases import condition_case_files
    from unveiler.sim.export import SensorModel, view_sensor
    from unveiler.sim.export import export_scenes as export

    placement = {name: value for name in ("elevation", "azimuth", "distance") if (value := getattr(args, name)) is not None}
    if args.views and placement:
        raise SystemExit(f"export-scenes: give the camera either with --views or with {', '.join('--' + n for n in placement)}, not both")
    try:
        sensor = SensorModel(pose_error_deg=args.pose_error_deg, pose_error_m=args.pose_error_m, **placement)
        views = {view: view_sensor(view, sensor) for view in args.views} if args.views else None
    except ValueError as exc:
        raise SystemExit(f"export-scenes: {exc}") from None
    if args.views and len(views or {}) != len(args.views):
        raise SystemExit(f"export-scenes: --views names a view twice: {args.views}")
    try:
        files = condition_case_files(args.cases, conditions(args.conditions), args.per_condition)
    except FileNotFoundError as exc:
        raise SystemExit(f"export-scenes: {exc}") from None
    folders = export(files, args.out, sensor=sensor, seed=args.seed) if views is None else export(files, args.out, seed=args.seed, views=views)
    print(f"{len(folders)} scene folders under {args.out}{f' ({len(files)} cases x views {list(views)})' if views else ''}")
    left_out = len(files) - len(folders) // (len(views) if views else 1)  # one folder per case and view
    if left_out:
        print(f"{left_out} case(s) left out: the oracle finds no acceptable next removal in their first state")
    return 0


def _collect_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.training.demonstrations import DemoConfig

    add_dataclass_flags(p, DemoConfig)
    p.add_argument("--workers", type=int, default=1, help="episodes in parallel processes (default 1)")
    p.add_argument("--out", required=True, help="the demonstration folder (a rerun resumes it)")


def collect(args: argparse.Namespace) -> int:
    """Collect teacher demonstrations (resumable)."""
    from unveiler.training.demonstrations import DemoConfig
    from unveiler.training.demonstrations import collect as run_collection

    config = config_or_exit(DemoConfig, args, "collect")
    manifest = run_collection(config, args.out, workers=args.workers)
    rate = manifest["throughput"]["labelled_decisions_per_hour"]
    print(
        f"{manifest['episodes']} episodes, {manifest['steps']} steps, {manifest['kept']} demonstrations kept "
        f"({manifest['errors']} episode errors); this run: {rate if rate is not None else '-'} labelled decisions per hour "
        f"on {args.workers} worker(s). Manifest: {Path(args.out) / 'manifest.json'}"
    )
    return 0


def _collect_outcomes_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.training.outcomes import ExploreConfig

    add_dataclass_flags(p, ExploreConfig)
    p.add_argument("--workers", type=int, default=1, help="episodes in parallel processes (default 1)")
    p.add_argument("--out", required=True, help="the outcome folder (a rerun resumes it)")


def collect_outcomes(args: argparse.Namespace) -> int:
    """Execute the decoder's top and sampled push-grasps and the analytic planner's; keep every attempt (resumable)."""
    from unveiler.training.outcomes import ExploreConfig
    from unveiler.training.outcomes import collect_outcomes as run_collection

    config = config_or_exit(ExploreConfig, args, "collect-outcomes")
    manifest = run_collection(config, args.out, workers=args.workers)
    rate = manifest["throughput"]["executed_attempts_per_hour"]
    print(
        f"{manifest['episodes']} episodes, {manifest['attempts']} executed attempts {manifest['results']} "
        f"({manifest['errors']} episode errors); this run: {rate if rate is not None else '-'} executed attempts per hour "
        f"on {args.workers} worker(s). Manifest: {Path(args.out) / 'manifest.json'}"
    )
    return 0


def _probe_outcomes_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.core.geometry import GRIPPERS

    p.add_argument(
        "records",
        nargs="+",
        help="cases.jsonl files of unveiler grasp-ceiling (run from the folder their case paths are relative to: the repository root for cases inside it)",
    )
    p.add_argument("--gripper", default="compact", choices=sorted(GRIPPERS), help="the gripper the probes were made with (default compact)")
    p.add_argument("--out", required=True, help="the outcome folder (a rerun keeps the shards written)")


def probe_outcomes(args: argparse.Namespace) -> int:
    """Turn the grasp ceiling's probes (many push-grasps from one rebuilt state) into outcome shards."""
    from unveiler.training.probe_outcomes import probe_outcomes as convert

    try:
        manifest = convert(args.records, args.out, gripper=args.gripper)
    except (ValueError, FileNotFoundError) as exc:
        raise ConfigurationError(str(exc)) from None
    print(f"{manifest['episodes']} states, {manifest['attempts']} executed attempts {manifest['results']}. Manifest: {Path(args.out) / 'manifest.json'}")
    return 0


def _collect_segmentation_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.sim.segmentation_data import SegmentationDataConfig

    add_dataclass_flags(p, SegmentationDataConfig)
    p.add_argument("--workers", type=int, default=1, help="shards rendered in parallel processes (default 1)")
    p.add_argument("--out", required=True, help="the collection folder (a rerun resumes it)")


def collect_segmentation(args: argparse.Namespace) -> int:
    """Render randomised scenes and cameras with their true instance labels, for the learned segmenter (resumable)."""
    from unveiler.sim.segmentation_data import SegmentationDataConfig, collect_segmentation_data

    config = config_or_exit(SegmentationDataConfig, args, "collect-segmentation")
    try:
        totals = collect_segmentation_data(config, args.out, workers=args.workers)
    except ValueError as exc:  # another collection's settings in --out
        raise ConfigurationError(str(exc)) from None
    print(
        f"{totals['shards_written']} shards written this run, {totals['examples']} examples; {len(totals['scene_errors'])} scenes could not be built, "
        f"{len(totals['failed_shards'])} shards failed{': ' + '; '.join(totals['failed_shards'][:3]) if totals['failed_shards'] else ''}"
    )
    return 1 if totals["failed_shards"] else 0


COMMANDS = (
    Command("make-cases", "generate the evaluation case files of the grid", _make_cases_arguments, make_cases),
    Command("export-scenes", "write simulated scenes as labelled RGB-D scene folders (a realistic sensor model)", _export_scenes_arguments, export_scenes),
    Command("collect", "collect teacher demonstrations for imitation learning (resumable)", _collect_arguments, collect),
    Command("collect-outcomes", "execute and label push-grasps for the decoder's success head (resumable)", _collect_outcomes_arguments, collect_outcomes),
    Command("probe-outcomes", "turn grasp-ceiling probes (many push-grasps from one state) into outcome shards", _probe_outcomes_arguments, probe_outcomes),
    Command(
        "collect-segmentation",
        "render randomised scenes and cameras with true instance labels for the learned segmenter (resumable)",
        _collect_segmentation_arguments,
        collect_segmentation,
    ),
)
