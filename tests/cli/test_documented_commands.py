"""Every ``unveiler`` command written in the README, the baselines' notes and specs, and the
reports' notes parses with today's flags (nothing is run)."""

import re
import shlex
import tomllib
from pathlib import Path

import pytest

from unveiler.cli import build_parser

ROOT = Path(__file__).resolve().parents[2]


def documented_commands():
    """(where, words) of each command line starting with ``unveiler`` in a fenced block of the
    notes (backslash continuations joined, comments dropped) and of each spec's [[requires]]."""
    found = []
    notes = [ROOT / "README.md", *sorted((ROOT / "baselines").rglob("README.md")), *sorted((ROOT / "reports").glob("*/README.md"))]
    for path in notes:
        for block in re.findall(r"```[a-z]*\n(.*?)```", path.read_text(), flags=re.S):
            for line in block.replace("\\\n", " ").splitlines():
                if not line.strip().startswith("unveiler "):
                    continue
                words = shlex.split(line, comments=True)
                if "..." not in words:
                    found.append((f"{path.relative_to(ROOT)}: {line.strip()[:60]}", words[1:]))
    for spec in sorted((ROOT / "baselines").glob("*.toml")):
        for requirement in tomllib.loads(spec.read_text()).get("requires", []):
            found.append((f"{spec.relative_to(ROOT)}: {requirement['command'][:60]}", shlex.split(requirement["command"])[1:]))
    return found


COMMANDS = documented_commands()


def test_the_notes_have_commands_of_every_documented_kind():
    assert {words[0] for _, words in COMMANDS} >= {"collect", "train", "ppo", "mdp-eval", "ship-weights", "selection-report", "eval", "experiment", "tiny-clip"}


@pytest.mark.parametrize("words", [w for _, w in COMMANDS], ids=[where for where, _ in COMMANDS])
def test_a_documented_command_parses(words):
    args = build_parser(only=words[0]).parse_args(words)
    assert callable(args.func)
