"""The ``unveiler`` command: one module per command group, each command a thin adapter over a
library function (the report wording, the files and the episode loops live in the library).

- :mod:`~unveiler.cli.run`: ``decide``, ``demo``;
- :mod:`~unveiler.cli.evaluate`: ``eval``, ``experiment``;
- :mod:`~unveiler.cli.data`: ``make-cases``, ``export-scenes``, ``collect``, ``collect-outcomes``;
- :mod:`~unveiler.cli.train`: ``train``, ``ppo``, ``mdp-eval``, ``ship-weights``;
- :mod:`~unveiler.cli.reports`: ``segmentation-report``, ``eval-selection``, ``selection-report``,
  ``calibration-report``, ``benchmark-report``;
- :mod:`~unveiler.cli.misc`: ``components``, ``tiny-clip``.

The flags of ``collect``, ``collect-outcomes``, ``train``, ``ppo`` and ``mdp-eval`` come from their config dataclasses
(:mod:`~unveiler.cli.config_flags`); a component with options is named ``name[key=value,...]``
(:mod:`unveiler.core.options`) everywhere.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from unveiler.cli import data, evaluate, misc, reports, run, train
from unveiler.cli.common import Command, ConfigurationError, command_line
from unveiler.core.options import mask_secrets

COMMANDS: tuple[Command, ...] = (*run.COMMANDS, *evaluate.COMMANDS, *data.COMMANDS, *train.COMMANDS, *reports.COMMANDS, *misc.COMMANDS)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``unveiler`` parser. ``only``: give just that command its arguments (the others are
    listed with their help), so that running ``decide`` does not import torch to build the
    flags of ``train``; None: every command's."""
    parser = argparse.ArgumentParser(prog="unveiler", description="Target retrieval from dense clutter.")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        p = sub.add_parser(command.name, help=command.help, description=command.help)
        if only is None or command.name == only:
            command.add_arguments(p)
            p.set_defaults(func=command.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``unveiler ARGV`` (default: ``sys.argv[1:]``); returns the exit status: 2 for a
    configuration error (:class:`~unveiler.cli.common.ConfigurationError`: one line on stderr,
    nothing run or written), as for a malformed command line."""
    words = list(sys.argv[1:] if argv is None else argv)
    known = {c.name for c in COMMANDS}
    args = build_parser(only=words[0] if words and words[0] in known else None).parse_args(words)
    args.command_line = mask_secrets(command_line(words))  # written into reports: api_key=... and the like redacted
    try:
        return int(args.func(args))
    except ConfigurationError as exc:
        print(f"unveiler {args.command}: error: {exc}", file=sys.stderr)
        return 2


__all__ = ["COMMANDS", "build_parser", "main"]
