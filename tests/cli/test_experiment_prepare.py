"""``experiment --prepare``: a spec's missing requirement runs through its command's own
arguments and adapter, only for the commands that make artefacts."""

from pathlib import Path

import pytest

from unveiler.cli import main
from unveiler.cli.evaluate import prepare

SPEC = """
[experiment]
name = "tiny"
table = "main"
episodes = 1
max_steps = 2
conditions = ["2-6-partial"]
out = "{out}"

[[methods]]
name = "Heur"
policy = "heuristic+analytic"

[[requires]]
path = "{path}"
command = "{command}"
"""


@pytest.mark.parametrize(
    "command", ["unveiler ship-weights runs/x/sre-compact.safetensors", "unveiler eval --policies sre+fcn", "unveiler collect --out runs/x", "rm -rf runs"]
)
def test_prepare_refuses_commands_that_make_no_artefact_of_their_own(tmp_path, command):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.format(out=tmp_path / "out", path=tmp_path / "missing", command=command))
    with pytest.raises(SystemExit, match=r"--prepare runs only the unveiler commands that make artefacts \(train, tiny-clip\)"):
        main(["experiment", str(spec), "--prepare"])


def test_prepare_runs_train_through_its_own_flags(monkeypatch, tmp_path, capsys):
    import unveiler.training.imitation as imitation

    seen = []

    def fake_train(config, data, out, command=None):
        seen.append((config, data, command))
        (Path(out) / "sre-compact.safetensors").parent.mkdir(parents=True, exist_ok=True)
        (Path(out) / "sre-compact.safetensors").write_bytes(b"weights")
        return {"epoch": [1]}

    monkeypatch.setattr(imitation, "train", fake_train)
    target = tmp_path / "run" / "sre-compact.safetensors"
    command = f"unveiler train sre --data data/a data/b --epochs 10 --lr-schedule cosine --model-opt binary_masks=true --out {tmp_path / 'run'}"
    prepare(command, target, "spec.toml")
    config, data, recorded = seen[0]
    assert (config.epochs, config.lr_schedule, config.model_options, data) == (10, "cosine", {"binary_masks": True}, ["data/a", "data/b"])
    assert recorded == command and target.exists() and f"preparing {target}" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="ran but did not make"):
        prepare(command, tmp_path / "run" / "other.safetensors", "spec.toml")


def test_prepare_writes_only_into_the_requirements_own_folder_outside_the_package(tmp_path):
    """issue 17, finding 8: a preparation cannot write into the package or away from its requirement."""
    import unveiler

    package = Path(unveiler.__file__).resolve().parent
    into_package = f"unveiler tiny-clip --out {package / 'assets' / 'weights'}"
    with pytest.raises(SystemExit, match="never writes into the package"):
        prepare(into_package, package / "assets" / "weights" / "config.json", "spec.toml")
    with pytest.raises(SystemExit, match="not inside the --out folder"):
        prepare(f"unveiler tiny-clip --out {tmp_path / 'a'}", tmp_path / "b" / "config.json", "spec.toml")
    assert not (tmp_path / "a").exists() and not (package / "assets" / "weights" / "config.json").exists()
