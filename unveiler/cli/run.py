"""``decide`` (one decision on a synthetic scene) and ``demo`` (simulated retrievals)."""

from __future__ import annotations

import argparse

from unveiler.cli.common import Command, add_tier_flags, cases_folder
from unveiler.core.runner import DEFAULT_MAX_STEPS


def _decide_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--objects", type=int, default=10, help="objects in the scene (default 10)")
    p.add_argument("--hidden", action="store_true", help="cover the target so it is not visible")
    p.add_argument("--selector", default="heuristic", help="the selector, options in brackets, e.g. 'heuristic[temperature=0.25]'")
    p.add_argument("--executor", default="analytic", help="the executor, options in brackets, e.g. 'analytic[variant=sample]'")
    p.add_argument("--image", help="write an overlay PNG of the decision here")


def decide(args: argparse.Namespace) -> int:
    """Build a synthetic cluttered scene, ask the policy for a decision and print it."""
    from unveiler.eval.demo import describe_decision, synthetic_decision
    from unveiler.overlay import write_overlay

    try:
        obs, decision = synthetic_decision(args.seed, args.objects, args.hidden, args.selector, args.executor)
    except (ValueError, TypeError) as exc:
        raise SystemExit(f"decide: {exc}") from None
    print(describe_decision(obs, decision, args.selector, args.executor, args.seed))
    if args.image:
        write_overlay(args.image, obs, decision)
        print(f"Overlay written to {args.image} (target red, chosen object green, push arrow and fingers)")
    return 0


def _demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=int, default=6, help="episodes, cycling through the grid's conditions (default 6)")
    p.add_argument(
        "--policy",
        default=None,
        help="a policy label, e.g. 'sre+fcn[weights=fcn-compact-outcomes.safetensors]+joint[top_k=3]' (default: the default planner for the tier's gripper)",
    )
    p.add_argument("--selector", default=None, help="with --executor (or alone, with fcn): that pair, deciding sequentially, instead of --policy")
    p.add_argument("--executor", default=None, help="with --selector (or alone, with sre): that pair, deciding sequentially")
    p.add_argument("--max-steps", type=int, default=DEFAULT_MAX_STEPS, help=f"step cap (default {DEFAULT_MAX_STEPS}, the paper's protocol; 15 is an option)")
    p.add_argument("--no-fallback", action="store_true", help="do not fall back to the next object when the executor finds no push-grasp")
    add_tier_flags(p)
    p.add_argument("--out", default="runs/demo", help="records and step images (a rerun resumes it; default runs/demo)")


def demo(args: argparse.Namespace) -> int:
    """Simulated retrievals: a few episodes on shipped unseen-object cases (of ``--tier``) at mixed densities."""
    from unveiler.eval.demo import default_demo_policy, run_demo

    if args.policy is not None and (args.selector or args.executor):
        raise SystemExit("demo: give --policy or --selector / --executor, not both")
    if args.selector or args.executor:
        policy = f"{args.selector or 'sre'}+{args.executor or 'fcn'}"
    else:
        policy = args.policy or default_demo_policy(args.tier)
    summary = run_demo(
        policy,
        args.episodes,
        args.max_steps,
        cases_folder(args),
        args.out,
        fallback=not args.no_fallback,
        tier=args.tier,
    )
    print()
    print(summary)
    return 0


COMMANDS = (
    Command("decide", "one decision on a synthetic (numpy-rendered) scene", _decide_arguments, decide),
    Command("demo", "simulated retrieval episodes on shipped cases, with a table and step images", _demo_arguments, demo),
)
