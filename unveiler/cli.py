"""The ``unveiler`` command: thin entry points over library functions."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np


def _parse_config(pairs: Sequence[str], flag: str) -> dict:
    """``key=value`` strings to a dict; values are read as JSON when they parse, else as text."""
    config = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"{flag} expects key=value, got {pair!r}")
        try:
            config[key] = json.loads(value)
        except json.JSONDecodeError:
            config[key] = value
    return config


def shipped_cases() -> Path:
    """The folder of evaluation case files that ships with the package."""
    from importlib import resources

    return Path(str(resources.files("unveiler.assets") / "cases"))


def decide(args: argparse.Namespace) -> int:
    """Build a synthetic cluttered scene, ask the policy for a decision and print it."""
    from unveiler import FactorisedPolicy, make_executor, make_selector
    from unveiler.core.seeding import make_rng
    from unveiler.synthetic import observe, random_scene

    objects, target = random_scene(make_rng(args.seed), n_objects=args.objects, hidden_target=args.hidden)
    obs = observe(objects, target)
    policy = FactorisedPolicy(
        make_selector(args.selector, **_parse_config(args.selector_opt, "--selector-opt")),
        make_executor(args.executor, **_parse_config(args.executor_opt, "--executor-opt")),
    )
    decision = policy.act(obs)
    sel, grasp = decision.selection, decision.plan.grasp
    target_text = f"object {obs.target_index}" if obs.target_visible else f"hidden (prior at pixel {tuple(round(v, 1) for v in obs.target_prior_px)})"
    print(f"Synthetic scene: seed {args.seed}, {obs.n_objects} visible objects, target {target_text}")
    print(f"Selector {args.selector!r}: remove object {sel.index} (rule: {sel.info.get('rule', '-')})")
    order = np.argsort(-sel.probs, kind="stable")
    print("  probabilities: " + ", ".join(f"{i}: {sel.probs[i]:.3f}" for i in order if sel.probs[i] >= 0.001))
    if grasp is None:
        print(f"Executor {args.executor!r}: no valid push-grasp ({decision.plan.info.get('reason')})")
    else:
        print(
            f"Executor {args.executor!r}: push-grasp at ({grasp.position[0]:+.3f}, {grasp.position[1]:+.3f}) m, "
            f"angle {np.degrees(grasp.angle):.1f} deg (bin {grasp.rotation_bin}), aperture {grasp.aperture * 1000:.1f} mm, "
            f"pixel {grasp.pixel}"
        )
    print(f"Timings: selector {decision.timings.selector_s * 1000:.1f} ms, executor {decision.timings.executor_s * 1000:.1f} ms")
    if args.image:
        _write_overlay(Path(args.image), obs, decision)
        print(f"Overlay written to {args.image} (target red, chosen object green, push arrow and fingers)")
    return 0


def _write_overlay(path: Path, obs, decision) -> None:
    import cv2

    from unveiler.overlay import decision_overlay

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), decision_overlay(obs, decision)):
        raise SystemExit(f"could not write the image {path}")


def _shipped_learned_weights() -> bool:
    from unveiler.nn.shipping import weights_folder

    return all((weights_folder() / name).is_file() for name in ("sre-compact.safetensors", "fcn-compact.safetensors"))


def demo(args: argparse.Namespace) -> int:
    """Simulated retrievals: a few episodes on shipped unseen-object cases at mixed densities."""
    # The shipped learned pair by default (reports/learned-vs-heuristic compares it with
    # heuristic + analytic); without shipped weights, the heuristic pair.
    learned = _shipped_learned_weights()
    args.selector = args.selector or ("sre" if learned else "heuristic")
    args.executor = args.executor or ("fcn" if learned else "analytic")
    from unveiler.eval.conditions import GRID
    from unveiler.eval.metrics import summarise
    from unveiler.eval.rollouts import Job, PolicySpec, case_files, run_job
    from unveiler.eval.tables import markdown_table

    out = Path(args.out)
    policy = PolicySpec.parse(f"{args.selector}+{args.executor}", fallback=not args.no_fallback)
    rows, start = [], time.perf_counter()
    for k in range(args.episodes):
        condition = GRID[k % len(GRID)]
        case = case_files(Path(args.cases) / condition.name)[k // len(GRID)]
        job = Job(policy, case, out / f"episode-{k}.json", args.max_steps, {"condition": condition.name})
        frames = out / f"episode-{k}"

        def draw(obs, decision, step, frames=frames):
            _write_overlay(frames / f"step-{step.step:02d}.png", obs, decision)

        record = run_job(job, on_step=draw)
        outcomes = " ".join(s.outcome.value for s in record.steps)
        print(f"episode {k} [{condition.name}, {case.name}]: {'retrieved' if record.success else 'not retrieved'} in {record.n_steps} steps: {outcomes}")
        rows.append((policy.label, condition.name, summarise([record])))
    print()
    print(markdown_table(rows))
    print(f"{args.episodes} episodes in {time.perf_counter() - start:.0f} s; records and step images in {out}/")
    return 0


def make_cases(args: argparse.Namespace) -> int:
    """Generate the evaluation case files of the grid."""
    from unveiler.eval.cases import generate_grid_cases
    from unveiler.eval.conditions import GRID, Condition

    conditions = tuple(Condition.parse(c) for c in args.conditions) if args.conditions else GRID
    rates = generate_grid_cases(args.out, args.per_condition, conditions, object_set=args.object_set, workers=args.workers, split=args.split)
    for name, rate in sorted(rates.items()):
        print(f"{name}: acceptance rate {rate:.2f} (scenes accepted / attempts)")
    return 0


def _eval_policies(args: argparse.Namespace) -> list:
    """The policies an ``eval`` names: one pair, a list, or the grid of selectors x executors."""
    from unveiler.eval.rollouts import PolicySpec

    fallback = not args.no_fallback
    modes = [bool(args.selector or args.executor), bool(args.policies), bool(args.grid)]
    if sum(modes) != 1:
        raise SystemExit("name the policies one way: --selector S --executor E, or --policies S+E ..., or --grid --selectors ... --executors ...")
    if args.grid:
        if not args.selectors or not args.executors:
            raise SystemExit("--grid needs --selectors and --executors")
        return [PolicySpec.parse(f"{s}+{e}", fallback=fallback) for s in args.selectors for e in args.executors]
    if args.policies:
        return [PolicySpec.parse(p, fallback=fallback) for p in args.policies]
    if not (args.selector and args.executor):
        raise SystemExit("--selector and --executor go together")
    return [PolicySpec.parse(f"{args.selector}+{args.executor}", fallback=fallback)]


def evaluate(args: argparse.Namespace) -> int:
    """Evaluate policies on the grid's shipped cases; write report.md, results.json, figures."""
    from unveiler.eval.conditions import GRID, Condition
    from unveiler.eval.protocol import EvalPlan, evaluate as run_evaluation
    from unveiler.eval.report import main_table, write_report

    try:
        policies = _eval_policies(args)
        conditions = tuple(Condition.parse(c) for c in args.conditions) if args.conditions else GRID
        plan = EvalPlan(
            tuple(policies), conditions, args.episodes, args.max_steps, Path(args.cases),
            decomposition=not args.no_decomposition, delta_rates=tuple(args.delta_rates), fallback=not args.no_fallback,
        )
        jobs = plan.jobs(Path(args.out))
    except (ValueError, FileNotFoundError) as exc:
        raise SystemExit(str(exc)) from None
    print(f"{len(jobs)} episodes ({len(plan.all_policies())} policies x {len(conditions)} conditions x {args.episodes}), max steps {args.max_steps}")
    result = run_evaluation(plan, args.out, workers=args.workers, backend=args.backend)
    command = args.command_line
    cases = "the shipped unseen-object cases (unveiler/assets/cases)" if Path(args.cases) == shipped_cases() else f"the cases in {args.cases}"
    report = write_report(result, args.out, command, cases, overlays=not args.no_overlays)
    print(main_table(result))
    print(f"Report: {report} ({result.wall_s:.0f} s)")
    return 0


def experiment(args: argparse.Namespace) -> int:
    """Run one experiment spec (``baselines/*.toml``): every method on its conditions, the usual
    report and ``table.md`` with the methods' display names."""
    from unveiler.core.records import write_text_atomic
    from unveiler.eval.experiments import ExperimentError, experiment_table, load_experiment
    from unveiler.eval.protocol import EvalPlan, evaluate as run_evaluation
    from unveiler.eval.report import write_report

    try:
        spec = load_experiment(args.spec)
    except ExperimentError as exc:
        raise SystemExit(str(exc)) from None
    for requirement in spec.missing():
        if not args.prepare:
            raise SystemExit(f"{spec.source}: {requirement.path} is missing; make it with `{requirement.command}` (or rerun with --prepare)")
        words = shlex.split(requirement.command)
        if words[:1] != ["unveiler"]:
            raise SystemExit(f"{spec.source}: --prepare runs only unveiler commands, not {requirement.command!r}")
        print(f"preparing {requirement.path}: {requirement.command}")
        main(words[1:])
    episodes = args.episodes or spec.episodes
    max_steps = args.max_steps or spec.max_steps
    out = Path(args.out or spec.out)
    plan = EvalPlan(tuple(m.policy for m in spec.methods), spec.conditions, episodes, max_steps, Path(args.cases), decomposition=False)
    print(f"{spec.title}: {len(plan.jobs(out))} episodes ({len(spec.methods)} methods x {len(spec.conditions)} conditions x {episodes}), max steps {max_steps}")
    result = run_evaluation(plan, out, workers=args.workers)
    cases = "the shipped unseen-object cases (unveiler/assets/cases)" if Path(args.cases) == shipped_cases() else f"the cases in {args.cases}"
    report = write_report(result, out, args.command_line, cases, overlays=False)
    efficiency = json.loads((out / "results.json").read_text())["efficiency"]
    table = experiment_table(spec, result, efficiency)
    header = (
        f"# {spec.title}\n\nProduced by `{args.command_line}` from `{spec.source}` on {cases}: {episodes} episodes per "
        f"condition, step cap {max_steps}, the same cases for every method. Every figure, with intervals: `report.md`.\n\n"
    )
    write_text_atomic(out / "table.md", header + table)
    print(table)
    print(f"Table: {out / 'table.md'}; report: {report} ({result.wall_s:.0f} s)")
    return 0


def segmentation_report(args: argparse.Namespace) -> int:
    """Mask precision and recall of the depth segmenter on the shipped rendered scenes."""
    from dataclasses import asdict

    from unveiler.core.records import write_text_atomic
    from unveiler.eval.conditions import GRID, Condition
    from unveiler.eval.segmentation import markdown, segmentation_accuracy
    from unveiler.perception.segmentation import DepthSegmenter

    try:
        segmenter = DepthSegmenter(**_parse_config(args.segmenter_opt, "--segmenter-opt"))
        conditions = tuple(Condition.parse(c) for c in args.conditions) if args.conditions else GRID
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"segmentation-report: {exc}") from None
    results = segmentation_accuracy(segmenter, Path(args.cases), conditions, args.scenes, args.iou)
    table = markdown(results)
    out = Path(args.out)
    write_text_atomic(out / "segmentation.md", f"# Segmentation without learned weights\n\nProduced by `{args.command_line}`: `DepthSegmenter` {asdict(segmenter)} on the heightmap of each case's first observation (two rendered RGB-D cameras fused, DESIGN section 6), against the simulator's visible masks; a predicted mask counts when its one-to-one (Hungarian) match reaches IoU {args.iou}. Target matched: the share of scenes where `TargetMatcher` (defaults) names the target's mask (on the segmented masks: one overlapping the true target's by that IoU), or none while it is hidden.\n\n{table}")
    write_text_atomic(out / "segmentation.json", json.dumps({"command": args.command_line, "segmenter": asdict(segmenter), "iou_threshold": args.iou, "results": results}, indent=1))
    print(table)
    print(f"Report: {out / 'segmentation.md'}")
    return 0


def export_scenes(args: argparse.Namespace) -> int:
    """Write simulated scenes as labelled RGB-D scene folders through the sensor model."""
    from unveiler.eval.conditions import GRID, Condition
    from unveiler.sim.export import export_scenes as export

    conditions = tuple(Condition.parse(c) for c in args.conditions) if args.conditions else GRID
    cases = []
    for condition in conditions:
        files = sorted((Path(args.cases) / condition.name).glob("*.json"))[: args.per_condition]
        if not files:
            raise SystemExit(f"no case files in {Path(args.cases) / condition.name}")
        cases += files
    folders = export(cases, args.out, seed=args.seed)
    print(f"{len(folders)} scene folders under {args.out}")
    return 0


def eval_selection(args: argparse.Namespace) -> int:
    """Selection accuracy of selectors on labelled RGB-D scenes, by visible objects (Table IV)."""
    from unveiler import make_selector
    from unveiler.core.records import write_text_atomic
    from unveiler.core.options import parse_component
    from unveiler.eval.scene_selection import markdown, scene_folders, selection_on_scenes

    try:
        folders = scene_folders(args.scenes)
        selectors = {}
        for text in args.selector:
            name, config = parse_component(text, text)
            selectors[text] = make_selector(name, **config)
    except (FileNotFoundError, ValueError, TypeError, KeyError) as exc:
        raise SystemExit(f"eval-selection: {exc}") from None
    summary = selection_on_scenes(selectors, folders)
    table = markdown(summary)
    out = Path(args.out)
    note = (
        f"# Selection accuracy on labelled RGB-D scenes (layout of the paper's Table IV)\n\nProduced by `{args.command_line}`: "
        f"{summary['scenes']} scenes under `{args.scenes}`, {summary['usable']} usable (the rest: no object segmented or no label on a mask; "
        "reasons in selection.json). Each scene goes through the real-camera path: depth to heightmap, `DepthSegmenter`, `TargetMatcher`; "
        "a pick is correct when its mask holds a labelled next removal. Rows by the number of segmented objects.\n\n"
    )
    write_text_atomic(out / "selection.md", note + table)
    write_text_atomic(out / "selection.json", json.dumps({"command": args.command_line, **summary}, indent=1))
    print(table)
    print(f"Report: {out / 'selection.md'}")
    return 0


def tiny_clip(args: argparse.Namespace) -> int:
    """Write a tiny randomly initialised CLIP model for offline runs of the clip selector."""
    from unveiler.selectors.clip import build_tiny_clip

    path = build_tiny_clip(args.out, seed=args.seed)
    print(f"tiny random CLIP (no grounding ability: for tests and offline demos) in {path}; use clip[model_dir={path}]")
    return 0


def collect(args: argparse.Namespace) -> int:
    """Collect teacher demonstrations (resumable)."""
    from unveiler.training.demonstrations import DemoConfig, collect as run_collection

    config = DemoConfig(
        teacher=args.teacher, split=args.split, episodes=args.episodes, first_episode=args.first_episode,
        max_steps=args.max_steps, executor={"variant": args.executor_variant}, learner=args.learner,
    )
    manifest = run_collection(config, args.out, workers=args.workers)
    rate = manifest["throughput"]["labelled_decisions_per_hour"]
    print(
        f"{manifest['episodes']} episodes, {manifest['steps']} steps, {manifest['kept']} demonstrations kept "
        f"({manifest['errors']} episode errors); this run: {rate if rate is not None else '-'} labelled decisions per hour "
        f"on {args.workers} worker(s). Manifest: {Path(args.out) / 'manifest.json'}"
    )
    return 0


def train_component(args: argparse.Namespace) -> int:
    """Imitation learning of the SRE or the decoder (resumable in the same --out folder)."""
    from unveiler.training.imitation import TrainConfig, train, weights_name

    config = TrainConfig(
        component=args.component, model=args.config, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
        seed=args.seed, threads=args.threads, feasibility=args.feasibility, collision_mask=args.collision_mask, lr_schedule=args.lr_schedule,
        augment=not args.no_augment, other_bins=args.other_bins, model_options=_parse_config(args.model_opt, "--model-opt"),
    )
    command = args.command_line
    curves = train(config, args.data, args.out, command=command)
    print(f"done: {len(curves['epoch'])} epochs; best weights in {Path(args.out) / weights_name(config)}")
    return 0


def finetune(args: argparse.Namespace) -> int:
    """PPO fine-tuning of the SRE in the selection MDP (resumable in the same --out folder)."""
    from dataclasses import fields

    from unveiler.training.ppo import PPOConfig, train_ppo
    from unveiler.training.selection_env import MDPConfig, RewardConfig

    def options(pairs, flag, config_type):
        given = _parse_config(pairs, flag)
        known = sorted(f.name for f in fields(config_type) if f.name not in ("mdp", "reward"))
        unknown = sorted(set(given) - set(known))
        if unknown:
            raise SystemExit(f"{flag}: unknown {config_type.__name__} field(s) {unknown}; known: {known}")
        return given

    try:
        config = PPOConfig(
            iterations=args.iterations, episodes_per_iteration=args.episodes, epochs=args.epochs, minibatch_size=args.minibatch_size,
            lr=args.lr, transition=args.transition, executor=args.executor, workers=args.workers, threads=args.threads,
            seed=args.seed, mdp=MDPConfig(horizon=args.horizon), reward=RewardConfig(**options(args.reward_opt, "--reward-opt", RewardConfig)),
            **options(args.ppo_opt, "--ppo-opt", PPOConfig),
        )
    except (ValueError, TypeError) as exc:
        raise SystemExit(str(exc)) from None
    curves = train_ppo(config, args.out, init=args.init, command=args.command_line)
    print(f"done: {curves['iteration'][-1] if curves['iteration'] else 0} iterations, {curves['env_steps'][-1] if curves['env_steps'] else 0} environment steps; weights in {Path(args.out) / 'sre-compact.safetensors'}")
    return 0


def mdp_eval(args: argparse.Namespace) -> int:
    """Greedy SRE episodes in the selection MDP (validation-split scenes), one row per weights file."""
    from unveiler import make_selector
    from unveiler.core.records import write_text_atomic
    from unveiler.core.seeding import split_seed
    from unveiler.training.ppo import greedy_returns
    from unveiler.training.selection_env import MDPConfig, SelectionEnv, make_transition

    env = SelectionEnv(make_transition(args.transition, args.executor), MDPConfig(n_objects=tuple(args.n_objects), occlusions=tuple(args.occlusions), horizon=args.horizon))
    seeds = [split_seed("val", args.first_episode + k) for k in range(args.episodes)]
    rows = {}
    for weights in args.weights:
        result = greedy_returns(make_selector("sre", weights=weights, threads=args.threads), env, seeds)
        rows[weights] = result
        print(
            f"{weights}: return {result['mean_return']:.3f}, success {result['success']:.2f}, length {result['mean_length']:.2f}, "
            f"failed attempts {result['failed_attempts']}, first pick a premature target {result['premature_first_target']}"
        )
    if args.out:
        write_text_atomic(args.out, json.dumps({"command": args.command_line, "transition": env.transition.name, "mdp": env.config(), "rows": rows}, indent=1))
    env.close()
    return 0


def ship_weights(args: argparse.Namespace) -> int:
    """Copy trained weights into the package with a SHA-256 manifest."""
    from unveiler.nn.shipping import ship

    manifest = ship([Path(p) for p in args.weights], args.dest)
    for name, entry in manifest["files"].items():
        print(f"{name}: {entry['bytes'] / 1e6:.2f} MB, sha256 {entry['sha256'][:16]}...")
    return 0


def selection_report(args: argparse.Namespace) -> int:
    """Held-out selection accuracy of selectors, per density and occlusion."""
    from unveiler import make_selector
    from unveiler.core.records import write_text_atomic
    from unveiler.eval.selection import held_out, markdown, selection_accuracy

    demos, levels = held_out(args.data, seed=args.seed)
    selectors = {}
    for name in args.selectors:
        selectors[name] = make_selector("sre", weights=args.sre_weights) if name == "sre" and args.sre_weights else make_selector(name)
    results = selection_accuracy(selectors, demos, levels)
    command = args.command_line
    table = markdown(results)
    out = Path(args.out)
    write_text_atomic(out / "selection.md", f"# Held-out selection accuracy (%)\n\nProduced by `{command}`: {len(demos)} held-out demonstrations (validation scenes of the imitation split), top-1 agreement with the teacher's label and with the oracle's acceptable set, by visible objects / occlusion level.\n\n{table}")
    write_text_atomic(out / "selection.json", json.dumps({"command": command, "results": results}, indent=1))
    print(table)
    return 0


def components(_: argparse.Namespace) -> int:
    """List the registered selectors and executors."""
    from unveiler import available_executors, available_selectors

    print("selectors: " + ", ".join(available_selectors()))
    print("executors: " + ", ".join(available_executors()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="unveiler", description="Target retrieval from dense clutter.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("decide", help="one decision on a synthetic (numpy-rendered) scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--objects", type=int, default=10, help="objects in the scene (default 10)")
    p.add_argument("--hidden", action="store_true", help="cover the target so it is not visible")
    p.add_argument("--selector", default="heuristic")
    p.add_argument("--executor", default="analytic")
    p.add_argument("--selector-opt", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--executor-opt", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--image", help="write an overlay PNG of the decision here")
    p.set_defaults(func=decide)

    p = sub.add_parser("demo", help="simulated retrieval episodes on shipped cases, with a table and step images")
    p.add_argument("--episodes", type=int, default=6, help="episodes, cycling through the grid's conditions (default 6)")
    p.add_argument("--selector", default=None, help="default: sre with the shipped weights (heuristic without them)")
    p.add_argument("--executor", default=None, help="default: fcn with the shipped weights (analytic without them)")
    p.add_argument("--max-steps", type=int, default=15)
    p.add_argument("--no-fallback", action="store_true", help="do not fall back to the next object when the executor finds no push-grasp")
    p.add_argument("--cases", default=str(shipped_cases()))
    p.add_argument("--out", default="runs/demo")
    p.set_defaults(func=demo)

    p = sub.add_parser("make-cases", help="generate the evaluation case files of the grid")
    p.add_argument("--out", default=str(shipped_cases()))
    p.add_argument("--per-condition", type=int, default=30, help="cases per condition; existing case files are kept")
    p.add_argument("--conditions", nargs="*", help="e.g. 9-12-full (default: the whole grid)")
    p.add_argument("--object-set", default="unseen")
    p.add_argument("--split", choices=["eval", "val"], default="eval", help="seed split: eval (the shipped cases) or val (tuning cases, e.g. with --object-set seen)")
    p.add_argument("--workers", type=int, default=1)
    p.set_defaults(func=make_cases)

    p = sub.add_parser("eval", help="evaluate selector+executor pairs on the grid: report, error decomposition, bound check")
    p.add_argument("--selector", help="one pair: the selector, options in brackets, e.g. 'noisy[rate=0.2]'")
    p.add_argument("--executor", help="one pair: the executor, e.g. 'fcn[collision_check=false]'")
    p.add_argument("--policies", nargs="+", help="several pairs, e.g. heuristic+analytic sre+fcn")
    p.add_argument("--grid", action="store_true", help="every pair of --selectors x --executors")
    p.add_argument("--selectors", nargs="+")
    p.add_argument("--executors", nargs="+")
    p.add_argument("--conditions", nargs="*", help="e.g. 9-12-full (default: the whole grid)")
    p.add_argument("--episodes", type=int, default=30, help="episodes per condition (default 30)")
    p.add_argument("--max-steps", type=int, default=15, help="step cap (default 15), printed in the report")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--backend", choices=["local", "ray"], default="local", help="ray: Ray tasks (pip install 'unveiler[ray]')")
    p.add_argument("--no-decomposition", action="store_true", help="skip the oracle and noisy-oracle runs and the bound check")
    p.add_argument("--delta-rates", nargs="+", type=float, default=[0.25, 0.5], help="wrong-pick injection rates for Delta")
    p.add_argument("--no-overlays", action="store_true", help="skip the selection-probability figures")
    p.add_argument("--no-fallback", action="store_true")
    p.add_argument("--cases", default=str(shipped_cases()))
    p.add_argument("--out", default="runs/eval")
    p.set_defaults(func=evaluate)

    p = sub.add_parser("experiment", help="run an experiment spec (baselines/*.toml): one table of the paper, every method side by side")
    p.add_argument("spec", help="a TOML spec, e.g. baselines/main_results.toml")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--episodes", type=int, default=None, help="override the spec's episodes per condition (e.g. a quick check)")
    p.add_argument("--max-steps", type=int, default=None, help="override the spec's step cap (e.g. 6, the paper's tighter budget)")
    p.add_argument("--prepare", action="store_true", help="run the spec's [[requires]] commands for what is missing (training can take tens of minutes)")
    p.add_argument("--cases", default=str(shipped_cases()))
    p.add_argument("--out", default=None, help="default: the spec's out")
    p.set_defaults(func=experiment)

    p = sub.add_parser("segmentation-report", help="mask precision and recall of the depth segmenter on rendered scenes")
    p.add_argument("--scenes", type=int, default=30, help="case files per condition (default 30)")
    p.add_argument("--conditions", nargs="*", help="e.g. 9-12-full (default: the whole grid)")
    p.add_argument("--iou", type=float, default=0.5, help="IoU a match needs (default 0.5)")
    p.add_argument("--segmenter-opt", action="append", default=[], metavar="KEY=VALUE", help="a DepthSegmenter field, e.g. edge_step=0.015")
    p.add_argument("--cases", default=str(shipped_cases()))
    p.add_argument("--out", default="reports/perception")
    p.set_defaults(func=segmentation_report)

    p = sub.add_parser("export-scenes", help="write simulated scenes as labelled RGB-D scene folders (a realistic sensor model)")
    p.add_argument("--per-condition", type=int, default=10)
    p.add_argument("--conditions", nargs="*", help="e.g. 2-6-partial (default: the whole grid)")
    p.add_argument("--seed", type=int, default=0, help="the sensor noise's seed")
    p.add_argument("--cases", default=str(shipped_cases()))
    p.add_argument("--out", required=True)
    p.set_defaults(func=export_scenes)

    p = sub.add_parser("eval-selection", help="selection accuracy on labelled RGB-D scenes (the paper's Table IV)")
    p.add_argument("--scenes", required=True, help="a folder of scene folders (each with a scene.json)")
    p.add_argument("--selector", nargs="+", default=["sre", "heuristic"], help="selectors, options in brackets, e.g. 'clip[model_dir=DIR]'")
    p.add_argument("--out", default="reports/real-path")
    p.set_defaults(func=eval_selection)

    p = sub.add_parser("tiny-clip", help="write a tiny random CLIP model (offline tests and demos of the clip selector)")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=tiny_clip)

    p = sub.add_parser("collect", help="collect teacher demonstrations for imitation learning (resumable)")
    p.add_argument("--teacher", choices=["heuristic", "oracle"], default="heuristic")
    p.add_argument("--split", choices=["train", "val"], default="train")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--first-episode", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=15)
    p.add_argument("--executor-variant", choices=["sample", "clearance"], default="sample", help="sample = the paper's Algorithm 2")
    p.add_argument("--learner", help="DAgger: this selector+executor acts (e.g. sre+fcn) while the teacher labels")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", required=True)
    p.set_defaults(func=collect)

    p = sub.add_parser("train", help="imitation learning of the SRE or the action decoder (resumable)")
    p.add_argument("component", choices=["sre", "decoder"])
    p.add_argument("--data", nargs="+", required=True, help="demonstration folders from `unveiler collect`")
    p.add_argument("--config", default="compact", choices=["compact", "paper"])
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--lr-schedule", choices=("constant", "cosine"), default="constant", help="cosine: decay the learning rate to 0 over the epochs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--feasibility", action="store_true", help="decoder: also learn where the analytic planner finds feasible starts")
    p.add_argument("--collision-mask", action="store_true", help="decoder: rank only the starts the executor's collision check lets through")
    p.add_argument("--other-bins", type=int, default=0, help="decoder: rotations besides the demonstrated one in each cross-entropy (0: per-rotation loss)")
    p.add_argument("--no-augment", action="store_true", help="no symmetry augmentation (SRE: the 8 symmetries of the workspace; decoder: mirroring across the push axis)")
    p.add_argument("--model-opt", action="append", default=[], metavar="KEY=VALUE", help="a field of the model config, e.g. binary_masks=true (SRE ablation) or condition=target (PPG decoder)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=train_component)

    p = sub.add_parser("ppo", help="PPO fine-tuning of the SRE from its imitation weights (resumable)")
    p.add_argument("--init", default=None, help="the imitation weights to start from (default: the shipped SRE)")
    p.add_argument("--iterations", type=int, default=60)
    p.add_argument("--episodes", type=int, default=48, help="episodes per iteration")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--minibatch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-5)
    p.add_argument("--horizon", type=int, default=15, help="H, the episode step limit")
    p.add_argument("--transition", choices=["ideal", "physical"], default="ideal", help="ideal: the oracle's removal check; physical: the executor's push-grasp")
    p.add_argument("--executor", default="fcn", help="the physical model's executor")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reward-opt", action="append", default=[], metavar="KEY=VALUE", help="a RewardConfig constant of Eq. 2, e.g. step_penalty=-0.1")
    p.add_argument("--ppo-opt", action="append", default=[], metavar="KEY=VALUE", help="another PPOConfig field, e.g. gae_lambda=0.8")
    p.add_argument("--out", required=True)
    p.set_defaults(func=finetune)

    p = sub.add_parser("mdp-eval", help="greedy SRE episodes in the selection MDP, to compare weights under one transition model")
    p.add_argument("weights", nargs="+", help="SRE checkpoints (a bare name is a shipped file)")
    p.add_argument("--transition", choices=["ideal", "physical"], default="ideal")
    p.add_argument("--executor", default="fcn")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--first-episode", type=int, default=500_000, help="first validation-split episode index")
    p.add_argument("--n-objects", type=int, nargs=2, default=[9, 12], metavar=("LO", "HI"))
    p.add_argument("--occlusions", nargs="+", default=["partial", "full"])
    p.add_argument("--horizon", type=int, default=15)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.set_defaults(func=mdp_eval)

    p = sub.add_parser("ship-weights", help="copy trained weights into the package with a SHA-256 manifest")
    p.add_argument("weights", nargs="+")
    p.add_argument("--dest", default=None, help="default: unveiler/assets/weights")
    p.set_defaults(func=ship_weights)

    p = sub.add_parser("selection-report", help="held-out selection accuracy against the teacher and the oracle")
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--selectors", nargs="+", default=["sre", "heuristic", "proximity"])
    p.add_argument("--sre-weights", default=None, help="default: the shipped weights")
    p.add_argument("--seed", type=int, default=0, help="the imitation split's seed")
    p.add_argument("--out", default="reports/learned")
    p.set_defaults(func=selection_report)

    p = sub.add_parser("components", help="list the registered selectors and executors")
    p.set_defaults(func=components)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.command_line = "unveiler " + " ".join(shlex.quote(a) for a in argv)  # written into reports
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
