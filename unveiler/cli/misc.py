"""``components`` (what the registry holds) and ``tiny-clip`` (a tiny random CLIP model)."""

from __future__ import annotations

import argparse

from unveiler.cli.common import Command


def components(_: argparse.Namespace) -> int:
    """List the registered selectors and executors."""
    from unveiler.core.registry import available_executors, available_selectors

    print("selectors: " + ", ".join(available_selectors()))
    print("executors: " + ", ".join(available_executors()))
    return 0


def _tiny_clip_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)


def tiny_clip(args: argparse.Namespace) -> int:
    """Write a tiny randomly initialised CLIP model for offline runs of the clip selector."""
    from unveiler.selectors.clip import build_tiny_clip

    path = build_tiny_clip(args.out, seed=args.seed)
    print(f"tiny random CLIP (no grounding ability: for tests and offline demos) in {path}; use clip[model_dir={path}]")
    return 0


def _no_arguments(_: argparse.ArgumentParser) -> None:
    """``components`` takes none."""


COMMANDS = (
    Command("components", "list the registered selectors and executors", _no_arguments, components),
    Command("tiny-clip", "write a tiny random CLIP model (offline tests and demos of the clip selector)", _tiny_clip_arguments, tiny_clip),
)
