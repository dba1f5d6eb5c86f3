"""``make-cases`` (evaluation case files), ``export-scenes`` (labelled RGB-D scene folders) and
``collect`` (teacher demonstrations) and ``collect-outcomes`` (executed push-grasps)."""

from __future__ import annotations

import argparse
from pathlib import Path

from unveiler.cli.common import Command, add_cases_flag, add_conditions_flag, conditions, config_or_exit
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
    p.add_argument("--seed", type=int, default=0, help="the sensor noise's seed")
    add_cases_flag(p)
    p.add_argument("--out", required=True)


def export_scenes(args: argparse.Namespace) -> int:
    """Write simulated scenes as labelled RGB-D scene folders through the sensor model."""
    from unveiler.eval.cases import condition_case_files
    from unveiler.sim.export import export_scenes as export

    try:
        files = condition_case_files(args.cases, conditions(args.conditions), args.per_condition)
    except FileNotFoundError as exc:
        raise SystemExit(f"export-scenes: {exc}") from None
    folders = export(files, args.out, seed=args.seed)
    print(f"{len(folders)} scene folders under {args.out}")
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


COMMANDS = (
    Command("make-cases", "generate the evaluation case files of the grid", _make_cases_arguments, make_cases),
    Command("export-scenes", "write simulated scenes as labelled RGB-D scene folders (a realistic sensor model)", _export_scenes_arguments, export_scenes),
    Command("collect", "collect teacher demonstrations for imitation learning (resumable)", _collect_arguments, collect),
    Command("collect-outcomes", "execute and label push-grasps for the decoder's success head (resumable)", _collect_outcomes_arguments, collect_outcomes),
)
