"""The ``unveiler`` command: thin entry points over library functions."""

from __future__ import annotations

import argparse
import json
import sys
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


def demo(args: argparse.Namespace) -> int:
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
        import cv2

        from unveiler.overlay import decision_overlay

        path = Path(args.image)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), decision_overlay(obs, decision)):
            raise SystemExit(f"could not write the image {path}")
        print(f"Overlay written to {path} (target red, chosen object green, push arrow and fingers)")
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
    p = sub.add_parser("demo", help="one decision on a synthetic scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--objects", type=int, default=10, help="objects in the scene (default 10)")
    p.add_argument("--hidden", action="store_true", help="cover the target so it is not visible")
    p.add_argument("--selector", default="heuristic")
    p.add_argument("--executor", default="analytic")
    p.add_argument("--selector-opt", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--executor-opt", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--image", help="write an overlay PNG of the decision here")
    p.set_defaults(func=demo)
    p = sub.add_parser("components", help="list the registered selectors and executors")
    p.set_defaults(func=components)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
