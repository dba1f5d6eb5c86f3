"""``eval`` (policies on the grid: report, error decomposition, bound check) and ``experiment``
(one spec of ``baselines/``: every method side by side)."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path
from typing import TYPE_CHECKING

import unveiler
from unveiler.cli.common import (
    Command,
    ConfigurationError,
    add_conditions_flag,
    add_gripper_flag,
    add_tier_flags,
    cases_folder,
    conditions,
    gripper_name,
    parse_command,
)
from unveiler.cli.misc import COMMANDS as MISC_COMMANDS
from unveiler.cli.train import COMMANDS as TRAIN_COMMANDS
from unveiler.core.options import mask_secrets
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.runner import DEFAULT_MAX_STEPS

if TYPE_CHECKING:
    from unveiler.eval.protocol import EvalPlan, EvalResult

PREPARABLE = tuple(c for c in (*TRAIN_COMMANDS, *MISC_COMMANDS) if c.name in ("train", "tiny-clip"))
"""The commands ``experiment --prepare`` runs for a spec's missing requirement (issue 17's
allow-list): training and the tiny test CLIP, each into its own ``--out`` folder outside the
package (never ``ship-weights``, which rewrites the package's weights and manifest)."""


def _eval_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.perception.segmentation import MASK_SOURCES

    p.add_argument("--selector", help="one pair: the selector, options in brackets, e.g. 'noisy[rate=0.2]'")
    p.add_argument("--executor", help="one pair: the executor, e.g. 'fcn[collision_check=false]'")
    p.add_argument("--policies", nargs="+", help="several pairs, e.g. heuristic+analytic sre+fcn")
    p.add_argument("--grid", action="store_true", help="every pair of --selectors x --executors")
    p.add_argument("--selectors", nargs="+")
    p.add_argument("--executors", nargs="+")
    add_conditions_flag(p)
    p.add_argument("--episodes", type=int, default=30, help="episodes per condition (default 30)")
    p.add_argument(
        "--max-steps",
        type=int,
        default=DEFAULT_MAX_STEPS,
        help=f"step cap (default {DEFAULT_MAX_STEPS}, the paper's protocol; 15 is an option), printed in the report",
    )
    add_extra_caps_flag(p, "none")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--backend", choices=["local", "ray"], default="local", help="ray: Ray tasks (pip install 'unveiler[ray]')")
    p.add_argument("--no-decomposition", action="store_true", help="skip the oracle and noisy-oracle runs and the bound check")
    p.add_argument("--delta-rates", nargs="+", type=float, default=[0.25, 0.5], help="wrong-pick injection rates for Delta")
    p.add_argument("--no-overlays", action="store_true", help="skip the selection-probability figures")
    p.add_argument("--no-fallback", action="store_true")
    p.add_argument("--keep-errors", action="store_true", help="take stored error records as finished (default: run their episodes again)")
    p.add_argument(
        "--record-outcomes",
        default=None,
        metavar="DIR",
        help="also write each played episode's executed push-grasps as outcome shards under DIR/<policy> (training data for the success head: "
        "record on tuning cases, --cases with validation seeds; training refuses the shipped cases' evaluation seeds)",
    )
    add_tier_flags(p)
    add_gripper_flag(p)
    p.add_argument(
        "--masks",
        choices=MASK_SOURCES,
        default="true",
        help="where the observations' masks and target index come from: the simulator's (true, default) or a segmenter run on the rendered "
        "RGB-D with the target matcher (segmenter: the default one; learned; depth), i.e. perception in the loop",
    )
    p.add_argument("--out", default="runs/eval")


def add_extra_caps_flag(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument(
        "--extra-caps",
        nargs="+",
        type=int,
        default=None,
        metavar="N",
        help=f"more step caps to report completion at, e.g. --extra-caps 15 (default {default}): the episodes run once, at the largest cap, "
        "and each other cap's figures are derived from their first steps",
    )


def eval_policies(args: argparse.Namespace) -> list[PolicySpec]:
    """The policies an ``eval`` names: one pair, a list, or the grid of selectors x executors."""
    fallback = not args.no_fallback
    modes = [bool(args.selector or args.executor), bool(args.policies), bool(args.grid)]
    if sum(modes) != 1:
        raise ConfigurationError("name the policies one way: --selector S --executor E, or --policies S+E ..., or --grid --selectors ... --executors ...")
    if args.grid:
        if not args.selectors or not args.executors:
            raise ConfigurationError("--grid needs --selectors and --executors")
        return [PolicySpec.parse(f"{s}+{e}", fallback=fallback) for s in args.selectors for e in args.executors]
    if args.policies:
        return [PolicySpec.parse(p, fallback=fallback) for p in args.policies]
    if not (args.selector and args.executor):
        raise ConfigurationError("--selector and --executor go together")
    return [PolicySpec.parse(f"{args.selector}+{args.executor}", fallback=fallback)]


def write_eval_report(result: EvalResult, out: Path, command: str, cases: str, overlays: bool, reference: str | None = None) -> Path:
    """The report of an evaluation: what it draws (each method's first decisions, when
    ``overlays``) and the learned parameters of its methods are gathered here and handed in;
    ``reference``: a policy label every other policy is also compared with (paired)."""
    from unveiler.eval.efficiency import count_parameters
    from unveiler.eval.replay import first_decisions
    from unveiler.eval.report import write_report

    drawn = first_decisions(result.plan) if overlays else ()
    return write_report(result, out, command, cases, drawn, parameters=count_parameters(result.plan.policies), reference=reference)


def evaluate(args: argparse.Namespace) -> int:
    """Evaluate policies on the grid's shipped cases; write report.md, results.json, figures."""
    from unveiler.eval.cases import describe_cases
    from unveiler.eval.protocol import EvalPlan
    from unveiler.eval.protocol import evaluate as run_evaluation
    from unveiler.eval.report import main_table

    policies: list[PolicySpec] = []
    cases = cases_folder(args)
    try:
        policies, chosen = eval_policies(args), conditions(args.conditions)
        plan = EvalPlan(
            tuple(policies),
            chosen,
            args.episodes,
            args.max_steps,
            Path(cases),
            decomposition=not args.no_decomposition,
            delta_rates=tuple(args.delta_rates),
            fallback=not args.no_fallback,
            extra_caps=tuple(args.extra_caps or ()),
            gripper=gripper_name(args, args.tier or "compact"),
            outcomes=Path(args.record_outcomes) if args.record_outcomes else None,
            masks=args.masks,
        )
        plan.check(build=True)
        jobs = plan.jobs(Path(args.out))
    except (ValueError, FileNotFoundError) as exc:
        raise ConfigurationError(mask_secrets(str(exc), [s for p in policies for s in p.secrets()])) from None
    args.command_line = mask_secrets(args.command_line, [s for p in policies for s in p.secrets()])
    print(f"{len(jobs)} episodes ({len(plan.all_policies())} policies x {len(chosen)} conditions x {args.episodes}), {caps_line(plan)}, {plan.gripper} gripper")
    result = run_evaluation(plan, args.out, workers=args.workers, backend=args.backend, keep_errors=args.keep_errors)
    report = write_eval_report(result, Path(args.out), args.command_line, played_on(describe_cases(cases), plan), overlays=not args.no_overlays)
    print(main_table(result))
    print(f"Report: {report} ({result.wall_s:.0f} s)")
    return 0


def played_on(cases: str, plan: EvalPlan) -> str:
    """What a report says the episodes were played on: the cases in words and the gripper."""
    masks = "" if plan.masks == "true" else f", masks and target from the {plan.masks!r} segmenter and the target matcher (perception in the loop)"
    return f"{cases} with the {plan.gripper} gripper{masks}"


def caps_line(plan: EvalPlan) -> str:
    """``max steps 6`` or ``max steps 6 (also reported at 15; run at 15)``."""
    if not plan.extra_caps:
        return f"max steps {plan.max_steps}"
    return f"max steps {plan.max_steps} (also reported at {', '.join(map(str, plan.extra_caps))}; run at {plan.run_cap})"


def _experiment_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="a TOML spec, e.g. baselines/main_results.toml")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--episodes", type=int, default=None, help="override the spec's episodes per condition (e.g. a quick check)")
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help=f"override the spec's step cap (a spec's default is {DEFAULT_MAX_STEPS}, the paper's protocol; 15 is an option)",
    )
    add_extra_caps_flag(p, "the spec's extra_caps")
    p.add_argument(
        "--prepare",
        action="store_true",
        help=f"run the spec's [[requires]] commands ({', '.join(c.name for c in PREPARABLE)}) for what is missing (training can take tens of minutes)",
    )
    add_tier_flags(p, tier_default=None, spec=True)
    add_gripper_flag(p, spec=True)
    p.add_argument(
        "--conditions", nargs="*", default=None, help="run only these of the spec's conditions, e.g. 9-12-partial 9-12-full (a later run adds the others)"
    )
    p.add_argument("--out", default=None, help="default: the spec's out")


def prepare(requirement_command: str, path: Path, source: object) -> None:
    """Make a spec's missing requirement by running its command (one of :data:`PREPARABLE`)
    through that command's own arguments and adapter; refuse any other command."""
    words = shlex.split(requirement_command)
    by_name = {c.name: c for c in PREPARABLE}
    if len(words) < 2 or words[0] != "unveiler" or words[1] not in by_name:
        raise SystemExit(
            f"{source}: --prepare runs only the unveiler commands that make artefacts ({', '.join(by_name)}), not {requirement_command!r}; "
            f"run it yourself if it is what you want, then rerun without --prepare"
        )
    command = by_name[words[1]]
    args = parse_command(command, words[2:])
    # What a preparation writes stays in its own --out folder, which holds the requirement and
    # lies outside the installed package (whose weights and manifest only ship-weights changes).
    out = Path(args.out).resolve()
    package = Path(unveiler.__file__).resolve().parent
    if out == package or package in out.parents:
        raise SystemExit(f"{source}: --prepare never writes into the package ({package}); `{requirement_command}` has --out {args.out}")
    if out not in Path(path).resolve().parents:
        raise SystemExit(f"{source}: the requirement {path} is not inside the --out folder ({args.out}) of `{requirement_command}`")
    print(f"preparing {path}: {requirement_command}")
    command.run(args)
    if not path.exists():
        raise SystemExit(f"{source}: `{requirement_command}` ran but did not make {path}")


def experiment(args: argparse.Namespace) -> int:
    """Run one experiment spec (``baselines/*.toml``): every method on its conditions, the usual
    report and ``table.md`` with the methods' display names."""
    from unveiler.eval.cases import describe_cases
    from unveiler.eval.experiments import ExperimentError, load_experiment, write_experiment_table
    from unveiler.eval.protocol import EvalPlan
    from unveiler.eval.protocol import evaluate as run_evaluation

    try:
        spec = load_experiment(args.spec)
    except ExperimentError as exc:
        raise ConfigurationError(str(exc)) from None
    for requirement in spec.missing():
        if not args.prepare:
            raise SystemExit(f"{spec.source}: {requirement.path} is missing; make it with `{requirement.command}` (or rerun with --prepare)")
        prepare(requirement.command, requirement.path, spec.source)
    episodes = spec.episodes if args.episodes is None else args.episodes
    max_steps = spec.max_steps if args.max_steps is None else args.max_steps
    extra_caps = tuple(c for c in (spec.extra_caps if args.extra_caps is None else args.extra_caps) if c != max_steps)
    tier = args.tier or spec.tier
    cases_path = cases_folder(args, tier)
    out = Path(args.out or spec.out)
    try:
        chosen = spec.conditions
        if args.conditions:
            chosen = conditions(args.conditions)
            if not set(chosen) <= set(spec.conditions):
                raise ValueError(f"--conditions {args.conditions} are not all among the spec's conditions {[c.name for c in spec.conditions]}")
        plan = EvalPlan(
            tuple(m.policy for m in spec.methods),
            chosen,
            episodes,
            max_steps,
            Path(cases_path),
            decomposition=False,
            extra_caps=extra_caps,
            gripper=gripper_name(args, tier, spec.gripper),
        )
        plan.check(build=True)
        jobs = plan.jobs(out)
    except (ValueError, FileNotFoundError) as exc:
        raise ConfigurationError(mask_secrets(f"{spec.source}: {exc}", [s for m in spec.methods for s in m.policy.secrets()])) from None
    print(
        f"{spec.title}: {len(jobs)} episodes ({len(spec.methods)} methods x {len(spec.conditions)} conditions x {episodes}), {caps_line(plan)}, {plan.gripper} gripper"
    )
    result = run_evaluation(plan, out, workers=args.workers)
    cases = played_on(describe_cases(cases_path), plan)
    report = write_eval_report(result, out, args.command_line, cases, overlays=False, reference=spec.reference_label())
    table, path = write_experiment_table(spec, result, out, args.command_line, cases, episodes, max_steps)
    print(table)
    print(f"Table: {path}; report: {report} ({result.wall_s:.0f} s)")
    return 0


def _prune_records_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("folders", nargs="+", help="evaluation folders (the --out of unveiler eval or experiment)")
    p.add_argument("--dry-run", action="store_true", help="count the records that would be dropped; write nothing")


def prune_records(args: argparse.Namespace) -> int:
    """Drop the records superseded by a rerun under other segmenter weights or perception settings."""
    from unveiler.core.episode_store import StoreBusyError
    from unveiler.eval.rollouts import STORE_SUFFIX, prune_superseded

    stores = sorted(p for folder in args.folders for p in (Path(folder) / "episodes").glob(f"*{STORE_SUFFIX}"))
    if not stores:
        raise SystemExit(f"prune-records: no episode stores (episodes/*{STORE_SUFFIX}) under {' '.join(args.folders)}")
    for path in stores:
        try:
            kept, dropped = prune_superseded(path, dry_run=args.dry_run)
        except StoreBusyError as exc:
            raise SystemExit(f"prune-records: {exc}") from None
        print(f"{path}: {kept} kept, {dropped} {'would be dropped' if args.dry_run else 'dropped'}")
    return 0


def _grasp_ceiling_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.core.geometry import GRIPPERS

    p.add_argument("--cases", nargs="+", required=True, help="folders of case files (e.g. data/tuning-compact/9-12-full); each is a row")
    p.add_argument("--policy", default=None, help="the planner's label (default: the gripper's default planner)")
    p.add_argument("--samples", type=int, default=16, help="push-grasps drawn from the decoder's map per state (default 16)")
    p.add_argument("--analytic", type=int, default=8, help="push-grasps from the analytic planner's sampling per state (default 8)")
    p.add_argument("--temperature", type=float, default=1.0, help="the decoder's sampling temperature (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seeds the draws, with each case's own seed (default 0)")
    p.add_argument("--gripper", choices=tuple(GRIPPERS), default="compact", help="the simulated gripper and the planners' (default compact)")
    p.add_argument("--every-object", action="store_true", help="also attempt the decoder's own push-grasp for every visible object")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", required=True, help="the folder written: cases.jsonl (one result per case; a rerun resumes), ceiling.json, README.md")


def grasp_ceiling_command(args: argparse.Namespace) -> int:
    """From each case's first state, how many of many proposed push-grasps lift the object the planner names."""
    from unveiler.eval.grasp_ceiling import CeilingConfig, grasp_ceiling

    try:
        config = CeilingConfig(args.policy, args.samples, args.analytic, args.temperature, args.seed, args.gripper, args.every_object)
        summaries = grasp_ceiling(args.cases, args.out, config, workers=args.workers, command=args.command_line)
    except (ValueError, FileNotFoundError) as exc:
        raise ConfigurationError(f"grasp-ceiling: {exc}") from None
    for name, s in summaries.items():
        rates = " ".join(f"{key} {s[key]['rate']:.3f}" for key in ("top", "sampled", "analytic", "best_of_all") if s[key]["rate"] is not None)
        print(f"{name}: {s['probed']} states probed, {s['errors']} errors; lift rates {rates}")
    print(f"Report: {Path(args.out) / 'README.md'}")
    return 0


COMMANDS = (
    Command("eval", "evaluate selector+executor pairs on the grid: report, error decomposition, bound check", _eval_arguments, evaluate),
    Command("experiment", "run an experiment spec (baselines/*.toml): one table of the paper, every method side by side", _experiment_arguments, experiment),
    Command(
        "grasp-ceiling",
        "from each case's first state, how many of many proposed push-grasps lift the object the planner names",
        _grasp_ceiling_arguments,
        grasp_ceiling_command,
    ),
    Command(
        "prune-records",
        "drop the episode records that a rerun under other segmenter weights or perception settings superseded",
        _prune_records_arguments,
        prune_records,
    ),
)
