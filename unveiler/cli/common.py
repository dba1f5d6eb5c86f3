"""What the command modules share: the :class:`Command` record and a few common flags."""

from __future__ import annotations

import argparse
import shlex
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

from unveiler.eval.conditions import GRID, Condition

T = TypeVar("T")


class ConfigurationError(SystemExit):
    """A command's configuration is wrong (an unknown component, a missing weights file, an
    unreadable case file, ...), found before anything runs or is written: :func:`unveiler.cli.main`
    prints the message as one line on stderr and returns exit status 2 (raised past ``main`` it
    exits with status 2 too). ``str(error)`` is the message."""

    def __init__(self, message: str) -> None:
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


@dataclass(frozen=True)
class Command:
    """One subcommand: its name and one-line help, the function that adds its arguments to a
    parser (config imports happen there, so that building another command's parser imports
    nothing heavy), and the adapter that runs it on the parsed arguments (exit status)."""

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


def command_line(words: Sequence[str]) -> str:
    """The command as one line (``unveiler ...``, shell-quoted): what reports record."""
    return "unveiler " + shlex.join(words)


def parse_command(command: Command, words: Sequence[str]) -> argparse.Namespace:
    """``words`` (the arguments after ``unveiler NAME``) parsed by ``command``'s own arguments,
    with ``command_line`` set: how ``experiment --prepare`` runs a spec's requirement."""
    parser = argparse.ArgumentParser(prog=f"unveiler {command.name}", description=command.help)
    command.add_arguments(parser)
    args = parser.parse_args(list(words))
    args.command_line = command_line([command.name, *words])
    return args


def add_cases_flag(parser: argparse.ArgumentParser) -> None:
    """``--cases``: the folder of case files, one subfolder per grid condition."""
    from unveiler.eval.cases import shipped_cases

    parser.add_argument("--cases", default=str(shipped_cases()), help="a folder of case files, one subfolder per condition (default: the shipped cases)")


def add_tier_flags(parser: argparse.ArgumentParser, tier_default: str | None = "compact", spec: bool = False) -> None:
    """``--tier`` (the object scale whose shipped cases are played) and ``--cases`` (a folder
    of case files, one subfolder per grid condition, which overrides the tier's shipped cases);
    :func:`cases_folder` resolves the two. ``tier_default`` None: the tier comes from elsewhere
    (an experiment spec's ``tier`` key, ``spec``), which ``--tier`` overrides."""
    from unveiler.eval.cases import TIERS

    where = "the spec's tier (compact without one)" if spec else f"{tier_default}"
    parser.add_argument(
        "--tier",
        choices=TIERS,
        default=tier_default,
        help=f"the object scale whose shipped cases are played when --cases is not given: compact (4-8 cm) or household (5-20 cm across); default {where}",
    )
    parser.add_argument("--cases", default=None, help="a folder of case files, one subfolder per condition (default: the shipped cases of --tier)")


def cases_folder(args: argparse.Namespace, tier: str | None = None) -> str:
    """The case folder a command plays: ``--cases`` when given, else the shipped cases of
    ``tier`` (default ``args.tier``, else compact; :func:`unveiler.eval.cases.shipped_cases`)."""
    from unveiler.eval.cases import shipped_cases

    if args.cases is not None:
        return str(args.cases)
    return str(shipped_cases(tier or getattr(args, "tier", None) or "compact"))


def add_gripper_flag(parser: argparse.ArgumentParser, spec: bool = False) -> None:
    """``--gripper``: a gripper preset (:data:`unveiler.core.geometry.GRIPPERS`) to play with
    instead of the tier's; :func:`gripper_name` resolves it."""
    from unveiler.core.geometry import GRIPPERS

    where = "the spec's gripper, else its tier's" if spec else "the tier's"
    parser.add_argument(
        "--gripper",
        choices=tuple(GRIPPERS),
        default=None,
        help=f"the simulated gripper and the one the executors plan for: compact (0.10 m aperture, 6 cm fingers) or household "
        f"(0.12 m aperture, 15.5 cm fingers); default {where} (compact for the compact tier, household for the household one)",
    )


def gripper_name(args: argparse.Namespace, tier: str, named: str | None = None) -> str:
    """The gripper preset a command plays with: ``--gripper`` when given, else ``named`` (e.g.
    an experiment spec's ``gripper``), else the tier's (:func:`unveiler.eval.cases.tier_gripper`)."""
    from unveiler.eval.cases import tier_gripper

    return getattr(args, "gripper", None) or named or tier_gripper(tier)


def add_conditions_flag(parser: argparse.ArgumentParser, example: str = "9-12-full") -> None:
    parser.add_argument("--conditions", nargs="*", help=f"e.g. {example} (default: the whole grid)")


def conditions(names: Sequence[str] | None) -> tuple[Condition, ...]:
    """The grid conditions named on the command line (``9-12-full``); all of them when none are."""
    return tuple(Condition.parse(name) for name in names) if names else GRID


def config_or_exit(config_type: type[T], args: argparse.Namespace, command: str) -> T:
    """The config a command's flags give (:func:`~unveiler.cli.config_flags.config_from_args`),
    a bad value ending the command with its message."""
    from unveiler.cli.config_flags import config_from_args

    try:
        return config_from_args(config_type, args)
    except ValueError as exc:
        raise SystemExit(f"{command}: {exc}") from None
