"""``train`` (imitation), ``ppo`` (fine-tuning), ``mdp-eval`` (greedy episodes in the selection
MDP) and ``ship-weights``. Their flags come from the config dataclasses (TrainConfig, PPOConfig
with MDPConfig and RewardConfig), so names, defaults and help have one source."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from unveiler.cli.common import Command, ConfigurationError, config_or_exit
from unveiler.cli.config_flags import add_dataclass_flags, field_help


def _train_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.training.imitation import COMPONENTS, TrainConfig

    p.add_argument("component", choices=COMPONENTS, help=field_help(TrainConfig, "component"))
    p.add_argument("--data", nargs="+", required=True, help="demonstration folders from `unveiler collect`")
    add_dataclass_flags(p, TrainConfig, exclude=("component",))
    p.add_argument("--out", required=True, help="the run folder (a rerun resumes it)")


def train_component(args: argparse.Namespace) -> int:
    """Imitation learning of the SRE or the decoder (resumable in the same --out folder)."""
    from unveiler.training.imitation import TrainConfig, train, weights_name

    config = config_or_exit(TrainConfig, args, "train")
    try:
        curves = train(config, args.data, args.out, command=args.command_line)
    except (ValueError, FileNotFoundError) as exc:  # the data or a resumed state does not fit the configuration
        raise ConfigurationError(str(exc)) from None
    print(f"done: {len(curves['epoch'])} epochs; best weights in {Path(args.out) / weights_name(config)}")
    return 0


def _ppo_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.training.ppo import PPOConfig

    p.add_argument("--init", default=None, help="the imitation weights to start from (default: the shipped SRE)")
    add_dataclass_flags(p, PPOConfig)
    p.add_argument("--out", required=True, help="the run folder (a rerun resumes it)")


def finetune(args: argparse.Namespace) -> int:
    """PPO fine-tuning of the SRE in the selection MDP (resumable in the same --out folder)."""
    from unveiler.training.ppo import PPOConfig, train_ppo

    config = config_or_exit(PPOConfig, args, "ppo")
    curves = train_ppo(config, args.out, init=args.init, command=args.command_line)
    iterations = curves["iteration"][-1] if curves["iteration"] else 0
    steps = curves["env_steps"][-1] if curves["env_steps"] else 0
    print(f"done: {iterations} iterations, {steps} environment steps; weights in {Path(args.out) / 'sre-compact.safetensors'}")
    return 0


def _mdp_eval_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.training.selection_env import TRANSITIONS, MDPConfig

    p.add_argument("weights", nargs="+", help="SRE checkpoints (a bare name is a shipped file)")
    p.add_argument("--transition", choices=TRANSITIONS, default="ideal", help="ideal: the oracle's removal check; physical: the executor's push-grasp")
    p.add_argument("--executor", default="fcn", help="the physical model's executor")
    p.add_argument("--episodes", type=int, default=30, help="episodes, the same scenes for every checkpoint (default 30)")
    p.add_argument("--first-episode", type=int, default=500_000, help="first validation-split episode index")
    # Evaluated where fine-tuning should help most: dense scenes, the target at least partly hidden.
    add_dataclass_flags(p, MDPConfig, defaults={"n_objects": (9, 12), "occlusions": ("partial", "full")})
    p.add_argument("--threads", type=int, default=1, help="the SRE's torch threads (default 1)")
    p.add_argument("--out", default=None, help="write the results as JSON here")


def mdp_eval(args: argparse.Namespace) -> int:
    """Greedy SRE episodes in the selection MDP (validation-split scenes), one row per weights file."""
    from unveiler.core.seeding import split_seed
    from unveiler.training.ppo import mdp_eval as run_mdp_eval
    from unveiler.training.selection_env import MDPConfig

    mdp = config_or_exit(MDPConfig, args, "mdp-eval")
    seeds = [split_seed("val", args.first_episode + k) for k in range(args.episodes)]
    run_mdp_eval(args.weights, args.transition, mdp, seeds, executor=args.executor, threads=args.threads, out=args.out, command=args.command_line)
    return 0


def _ship_weights_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("weights", nargs="+")
    p.add_argument("--dest", default=None, help="default: unveiler/assets/weights")


def ship_weights(args: argparse.Namespace) -> int:
    """Copy trained weights into the package with a SHA-256 manifest."""
    from unveiler.nn.shipping import ship

    manifest = ship([Path(p) for p in args.weights], args.dest)
    for name, entry in manifest["files"].items():
        print(f"{name}: {entry['bytes'] / 1e6:.2f} MB, sha256 {entry['sha256'][:16]}...")
    return 0


def _train_segmenter_arguments(p: argparse.ArgumentParser) -> None:
    from unveiler.training.segmenter import SegmenterTrainConfig

    p.add_argument("--data", nargs="+", required=True, help="collections from `unveiler collect-segmentation`")
    add_dataclass_flags(p, SegmenterTrainConfig)
    p.add_argument("--out", required=True, help="the run folder (a rerun resumes it)")


def train_segmenter(args: argparse.Namespace) -> int:
    """Train the learned instance segmenter on rendered collections (resumable in the same --out folder)."""
    from unveiler.training.segmenter import SegmenterTrainConfig
    from unveiler.training.segmenter import train_segmenter as run_training

    config = config_or_exit(SegmenterTrainConfig, args, "train-segmenter")
    try:
        result = run_training(args.data, args.out, config, command=args.command_line)
    except (ValueError, FileNotFoundError) as exc:  # the data or a resumed state does not fit
        raise ConfigurationError(str(exc)) from None
    best = result["best"]
    print(
        f"done: best epoch {best['epoch']} (validation precision {best['val']['precision']:.3f}, recall {best['val']['recall']:.3f}); weights in {Path(args.out) / 'best.safetensors'}"
    )
    return 0


def _segmenter_validation_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--weights",
        nargs="+",
        required=True,
        help="segmenter checkpoints to compare (a run's best.safetensors or the shipped file name), each optionally with post-processing options: 'PATH[min_seed_px=8]'",
    )
    p.add_argument("--data", nargs="*", default=[], help="training collections: their held-out shards are scored (as train-segmenter holds them out)")
    p.add_argument("--whole", nargs="*", default=[], help="collections rendered for checking only: every view is scored")
    p.add_argument("--val-fraction", type=float, default=0.1, help="train-segmenter's --val-fraction (share of each collection's last shards held out)")
    p.add_argument("--out", help="write the table (Markdown) and the scores (JSON beside it) here")


def segmenter_validation(args: argparse.Namespace) -> int:
    """Compare segmenter weights on the same held-out views with the shipped post-processing."""
    from unveiler.core.records import write_text_atomic
    from unveiler.training.segmenter import held_out_scores, held_out_table

    if not 0 < args.val_fraction < 1:
        raise ConfigurationError(f"--val-fraction must be in (0, 1), got {args.val_fraction}")
    if not args.data and not args.whole:
        raise ConfigurationError("give collections with --data (their held-out shards) or --whole (every view)")
    try:
        result = held_out_scores(args.weights, args.data, args.val_fraction, args.whole)
    except (ValueError, FileNotFoundError) as exc:
        raise ConfigurationError(str(exc)) from None
    table = f"Produced by `{args.command_line}`.\n\n" + held_out_table(result)
    print(table, end="")
    if args.out:
        out = Path(args.out)
        write_text_atomic(out, table)
        write_text_atomic(out.with_suffix(".json"), json.dumps(result, indent=1))
    return 0


COMMANDS = (
    Command("train", "imitation learning of the SRE or the action decoder (resumable)", _train_arguments, train_component),
    Command("train-segmenter", "train the learned instance segmenter on rendered scenes (resumable)", _train_segmenter_arguments, train_segmenter),
    Command(
        "segmenter-validation",
        "compare segmenter weights on the same held-out rendered views (precision and recall per collection and camera)",
        _segmenter_validation_arguments,
        segmenter_validation,
    ),
    Command("ppo", "PPO fine-tuning of the SRE from its imitation weights (resumable)", _ppo_arguments, finetune),
    Command("mdp-eval", "greedy SRE episodes in the selection MDP, to compare weights under one transition model", _mdp_eval_arguments, mdp_eval),
    Command("ship-weights", "copy trained weights into the package with a SHA-256 manifest", _ship_weights_arguments, ship_weights),
)
