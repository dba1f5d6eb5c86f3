"""Flags derived from the config dataclasses: one source of names, defaults and help."""

import argparse
import re
import subprocess
import sys
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, Literal

import pytest

from unveiler.cli import build_parser, main
from unveiler.cli.config_flags import add_dataclass_flags, config_from_args, format_default


def help_entries(command):
    """``unveiler COMMAND --help`` as {flag: its whole entry, whitespace collapsed}."""
    text = build_parser(only=command)._subparsers._group_actions[0].choices[command].format_help()
    entries = re.split(r"\n  (?=-)", text)  # every option's entry starts on a line of its own, indented two spaces
    return {entry.split()[0]: " ".join(entry.split()) for entry in entries[1:]}


def default_of(f):
    return f.default if f.default is not MISSING else f.default_factory()


def flag_of(f):
    """A bool field's flag turns its default around; others take the field's name (or metadata's flag)."""
    if isinstance(f.default, bool):
        return ("--no-" if f.default else "--") + f.name.replace("_", "-")
    return f.metadata.get("flag", "--" + f.name.replace("_", "-"))


def test_train_help_shows_every_train_config_default():
    from unveiler.training.imitation import TrainConfig

    entries = help_entries("train")
    for f in fields(TrainConfig):
        if f.name == "component":  # the positional argument
            continue
        entry = entries[flag_of(f)]
        assert f"(default: {format_default(default_of(f))}" in entry, (f.name, entry)
        assert " ".join(f.metadata["help"].split()) in entry


def test_a_changed_default_shows_in_the_help_with_no_other_edit(monkeypatch):
    from unveiler.training import imitation

    @dataclass(frozen=True)
    class Changed(imitation.TrainConfig):
        epochs: int = field(default=99, metadata={"help": "passes over the training demonstrations"})

    monkeypatch.setattr(imitation, "TrainConfig", Changed)
    assert "(default: 99)" in help_entries("train")["--epochs"]
    args = build_parser(only="train").parse_args(["train", "sre", "--data", "d", "--out", "o"])
    assert config_from_args(Changed, args).epochs == 99


@pytest.mark.parametrize(
    "argv, config_path, expected",
    [
        (["train", "decoder", "--data", "d", "--out", "o"], ("unveiler.training.imitation", "TrainConfig"), {"component": "decoder"}),
        (["ppo", "--out", "o"], ("unveiler.training.ppo", "PPOConfig"), {}),
        (["collect", "--out", "o"], ("unveiler.training.demonstrations", "DemoConfig"), {}),
    ],
)
def test_no_flags_give_the_dataclass_defaults(argv, config_path, expected):
    import importlib

    config_type = getattr(importlib.import_module(config_path[0]), config_path[1])
    args = build_parser(only=argv[0]).parse_args(argv)
    assert config_from_args(config_type, args) == config_type(**expected)


def test_mdp_eval_has_its_own_defaults():
    from unveiler.training.selection_env import MDPConfig

    args = build_parser(only="mdp-eval").parse_args(["mdp-eval", "w.safetensors"])
    assert config_from_args(MDPConfig, args) == MDPConfig(n_objects=(9, 12), occlusions=("partial", "full"))
    assert "(default: 9 12)" in help_entries("mdp-eval")["--n-objects"]


def test_documented_flags_keep_their_names(monkeypatch, tmp_path):
    """The flags README.md and baselines/ use: --no-augment, --model-opt, --episodes (PPO), --executor-opt."""
    import unveiler.training.demonstrations as demonstrations
    import unveiler.training.imitation as imitation

    seen = []
    monkeypatch.setattr(imitation, "train", lambda config, data, out, command=None: seen.append(config) or {"epoch": [1]})
    argv = "train sre --data d --epochs 10 --lr-schedule cosine --no-augment --model-opt binary_masks=true --model-opt heads=2 --out".split()
    assert main([*argv, str(tmp_path)]) == 0
    assert (seen[0].epochs, seen[0].lr_schedule, seen[0].augment, seen[0].model_options) == (10, "cosine", False, {"binary_masks": True, "heads": 2})
    manifest = {"episodes": 1, "steps": 1, "kept": 1, "errors": 0, "throughput": {"labelled_decisions_per_hour": None}}
    monkeypatch.setattr(demonstrations, "collect", lambda config, out, workers=1: seen.append(config) or manifest)
    assert main(["collect", "--teacher", "oracle", "--executor-opt", "variant=clearance", "--episodes", "400", "--out", str(tmp_path)]) == 0
    assert (seen[1].teacher, seen[1].executor, seen[1].episodes) == ("oracle", {"variant": "clearance"}, 400)
    with pytest.raises(SystemExit, match="not key=value"):
        main(["train", "sre", "--data", "d", "--model-opt", "binary_masks", "--out", str(tmp_path)])


@dataclass(frozen=True)
class Inner:
    """Inner settings. More text."""

    depth: int = field(default=3, metadata={"help": "how deep"})


@dataclass(frozen=True)
class Toy:
    flag_off: bool = field(default=False, metadata={"help": "turn on"})
    flag_on: bool = field(default=True, metadata={"help": "turn off"})
    rate: float = field(default=0.5, metadata={"help": "a rate (%)"})
    name: str | None = field(default=None, metadata={"help": "a name"})
    mode: Literal["a", "b"] = field(default="a", metadata={"help": "a mode"})
    pair: tuple[int, int] = field(default=(1, 2), metadata={"help": "a pair"})
    names: tuple[str, ...] = field(default=("x",), metadata={"help": "names", "choices": ("x", "y")})
    options: dict[str, Any] = field(default_factory=lambda: {"k": 1}, metadata={"help": "options", "flag": "--opt"})
    inner: Inner = field(default_factory=Inner, metadata={"help": "nested"})


def toy(argv):
    parser = argparse.ArgumentParser()
    add_dataclass_flags(parser, Toy)
    return config_from_args(Toy, parser.parse_args(argv)), parser


def test_every_field_type_round_trips():
    assert toy([])[0] == Toy()
    config, parser = toy("--flag-off --no-flag-on --rate 0.25 --name n --mode b --pair 3 4 --names y x --opt k=2 --opt j=true --depth 5".split())
    assert config == Toy(True, False, 0.25, "n", "b", (3, 4), ("y", "x"), {"k": 2, "j": True}, Inner(5))
    text = parser.format_help()
    assert "Inner: Inner settings:" in text and "a rate (%)" in text and "k=1" in text
    with pytest.raises(SystemExit):
        toy(["--mode", "c"])
    with pytest.raises(SystemExit):
        toy(["--names", "z"])


def test_defaults_read_as_one_would_type_them():
    values = (3e-4, (2, 12), {}, {"variant": "sample", "on": True}, None, True, "cosine")
    assert [format_default(v) for v in values] == ["0.0003", "2 12", "none", "variant=sample,on=true", "none", "on", "cosine"]


def test_a_field_without_help_or_an_unknown_exclusion_is_refused():
    @dataclass(frozen=True)
    class Bare:
        size: int = 1

    with pytest.raises(ValueError, match="Bare.size has no help text"):
        add_dataclass_flags(argparse.ArgumentParser(), Bare)
    with pytest.raises(ValueError, match="no field"):
        add_dataclass_flags(argparse.ArgumentParser(), Toy, exclude=("sizes",))


def test_a_command_builds_only_its_own_flags():
    """``unveiler decide`` must not import torch or the simulator to build the flags of ``train`` or ``ppo``."""
    code = (
        "import sys; from unveiler.cli import main; main(['decide', '--objects', '4']);"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'pybullet'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
    assert out == "[]"
