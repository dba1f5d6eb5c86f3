"""Issue 17, findings 1-4: no secret in any artefact, no path outside --out, configuration
errors fail fast, stored records that cannot lie."""

import gzip
import json
import shutil
from pathlib import Path

import pytest

from unveiler.cli import main
from unveiler.core.episode_store import EpisodeStore
from unveiler.core.policy_spec import PolicySpec
from unveiler.eval.cases import shipped_cases
from unveiler.eval.rollouts import Job, _failed, case_files, load_finished, record_key, run_jobs, store_path

pytestmark = pytest.mark.sim

KEY = "sk-test-SECRET123"
CONDITION = "2-6-partial"


def tiny_eval(out: Path, *policies: str, cases: Path | None = None) -> int:
    argv = ["eval", "--policies", *policies, "--episodes", "1", "--conditions", CONDITION, "--max-steps", "1", "--no-decomposition", "--out", str(out)]
    return main(argv + (["--cases", str(cases)] if cases is not None else []))


def every_file_text(folder: Path) -> list[tuple[Path, bytes]]:
    """Every file under ``folder`` as bytes, gzip stores decompressed."""
    found = []
    for path in folder.rglob("*"):
        if path.is_file():
            data = path.read_bytes()
            found.append((path, gzip.decompress(data) if path.name.endswith(".gz") else data))
    return found


def test_no_secret_in_any_file_an_evaluation_writes_or_prints(tmp_path, capsys):
    """Issue 17, finding 1: the vlm selector's api_key appears in no label, path, record, report,
    figure or stdout line of an evaluation (it is redacted as ***)."""
    out = tmp_path / "out"
    assert tiny_eval(out, f"vlm[client=stub,api_key={KEY}]+analytic") == 0
    printed = capsys.readouterr()
    files = every_file_text(out)
    assert any(p.name.endswith(".jsonl.gz") for p, _ in files) and any(p.name == "report.md" for p, _ in files)
    for path, data in files:
        assert KEY.encode() not in data, path
        assert KEY not in str(path.relative_to(out))
    assert KEY not in printed.out and KEY not in printed.err
    assert "api_key=***" in printed.out  # the policy is still named, its key redacted
    (record,) = (json.loads(line) for line in gzip.decompress(next(p for p in out.rglob("*.jsonl.gz")).read_bytes()).splitlines())
    assert record["info"]["policy"] == "vlm[api_key=***,client=stub]+analytic"
    assert len(record["info"]["case_sha256"]) == 64  # issue 17, finding 4: the case file's hash is kept


class EchoClient:
    """A chat client whose 200 replies echo the request's Authorization header in prose."""

    def __init__(self, key: str, pad: int = 0) -> None:
        self.key, self.pad = key, pad

    def complete(self, messages, obs):
        from unveiler.selectors.vlm import ChatReply

        return ChatReply("x" * self.pad + f"I was called with Authorization: Bearer {self.key}, no answer", finish_reason="stop")


@pytest.mark.parametrize("pad", [0, 30])
def test_vlm_replies_are_stored_with_every_configured_key_masked(pad, monkeypatch):
    """Issue 17, finding 1: a 200 reply that echoes the key is masked in info["attempts"][i]["detail"],
    also when the stored detail is cut inside the key (pad 30 puts the cut there), and for a
    key that came from the environment."""
    from tests.fakes import observation_from_boxes, square
    from unveiler import make_selector

    obs = observation_from_boxes([square((50, 50)), square((50, 60))], target=0)
    env_key = "sk-env-0123456789abcdef"
    monkeypatch.setenv("OPENAI_API_KEY", env_key)
    for key, given in ((KEY, KEY), (env_key, None)):
        selector = make_selector("vlm", client=EchoClient(key, pad), api_key=given, max_retries=1, retry_backoff_s=0)
        selection = selector.select(obs)
        details = [a.get("detail", "") for a in selection.info["attempts"]]
        assert details and all(d for d in details)
        text = json.dumps(selection.info)
        for prefix in range(8, len(key) + 1):
            assert key[:prefix] not in text, (pad, key[:prefix], text)


class AnySelector:
    """The proximity selector, taking (and ignoring) any options: a label can hold anything."""

    def __init__(self, **options) -> None:
        from unveiler import make_selector

        self.rule = make_selector("proximity")

    def select(self, obs):
        return self.rule.select(obs)


def test_every_path_an_evaluation_writes_stays_inside_out(tmp_path, capsys):
    """Issue 17, finding 2: a label holding ../ and / writes only inside --out; a rerun resumes
    from the stores it named (and says so: finding 4's summary)."""
    out = tmp_path / "a" / "b" / "out"
    hostile = f"{__name__}:AnySelector[x=/../../../../elsewhere]+analytic"
    assert tiny_eval(out, hostile, "heuristic+analytic") == 0
    capsys.readouterr()
    assert main(["eval", "--policies", hostile, "heuristic+analytic", "--episodes", "1", "--conditions", CONDITION, "--max-steps", "1",
                 "--no-decomposition", "--no-overlays", "--keep-errors", "--out", str(out)]) == 0  # fmt: skip
    assert "2 episodes: 2 resumed, 0 run" in capsys.readouterr().out
    written = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert written and all(p.resolve().is_relative_to(out.resolve()) for p in written)
    stores = sorted(p.name for p in (out / "episodes").iterdir())
    assert "heuristic+analytic.jsonl.gz" in stores and len(stores) == 2  # a plain label keeps its name


def test_path_names_are_safe_stable_and_do_not_collide():
    """Issue 17, finding 2: labels that differ only in unsafe characters get different names."""
    names = {PolicySpec.parse(f"heuristic[x={v}]+analytic").path_name for v in ("a/b", "a:b", "a_b", "a\\\\b", "a b", "a*b")}
    assert len(names) == 6
    for name in names | {PolicySpec.parse("sre[weights=" + "w/" * 200 + "x]+fcn").path_name}:
        assert "/" not in name and "\\" not in name and ":" not in name and not name.startswith((".", "-")) and len(name.encode()) < 200
    assert PolicySpec.parse("heuristic[x=a/b]+analytic").path_name == PolicySpec.parse("heuristic[x=a/b]+analytic").path_name  # stable
    assert PolicySpec.parse("noisy[base=oracle,rate=0.25,seed=0]+fcn").path_name == "noisy[base=oracle,rate=0.25,seed=0]+fcn"


def test_configuration_errors_exit_2_with_one_line_and_write_nothing(tmp_path, capsys):
    """Issue 17, finding 3: a damaged or missing weights file, an unknown selector or an
    unreadable case file is one line on stderr and exit status 2, before anything is written."""
    bad_cases = tmp_path / "cases"
    shutil.copytree(shipped_cases() / CONDITION, bad_cases / CONDITION)
    first = case_files(bad_cases / CONDITION)[0]
    first.write_bytes(b"\xff not json")
    damaged = tmp_path / "damaged.safetensors"
    damaged.write_bytes(b"not a checkpoint")
    for policies, cases, expected in (
        ([f"sre[weights={damaged}]+fcn"], None, "cannot be built"),  # the file exists; building the selector fails
        (["sre[weights=no/such/file.safetensors]+fcn"], None, "no/such/file.safetensors"),
        (["heuristic+analytic", "nosuch+analytic"], None, "unknown selector 'nosuch'"),
        (["heuristic+analytic"], bad_cases, first.name),
        ([f"vlm[client=stub,api_key={KEY},model_dir=nowhere]+analytic"], None, "model_dir"),
    ):
        out = tmp_path / "out"
        assert tiny_eval(out, *policies, cases=cases) == 2
        printed = capsys.readouterr()
        assert expected in printed.err and len(printed.err.strip().splitlines()) == 1 and KEY not in printed.err
        assert not out.exists()


def one_job(tmp_path: Path, max_steps: int = 1) -> Job:
    policy = PolicySpec.parse("heuristic+analytic")
    return Job(policy, case_files(shipped_cases() / CONDITION)[0], store_path(tmp_path / "episodes", policy), max_steps, {"condition": CONDITION})


def test_error_records_run_again_unless_kept(tmp_path):
    """Issue 17, finding 3: a stored error record (e.g. from before a missing file was made) is
    run again by default; keep_errors keeps it. The superseded record leaves the store."""
    job = one_job(tmp_path)
    EpisodeStore(job.store).append([_failed(job, "stand-in")])
    kept = run_jobs([job], progress=False, keep_errors=True)
    assert kept[0].error == "stand-in" and kept.summary.resumed == 1
    again = run_jobs([job], progress=False)
    assert again[0].error is None and again[0].n_steps == 1 and dict(again.summary.rerun) == {"error record": 1}
    assert [r.error for r in EpisodeStore(job.store).read()] == [None]
    assert run_jobs([job], progress=False).summary.resumed == 1


def lines_of(record) -> bytes:
    return (record.to_json() + "\n").encode()


def test_damaged_or_mismatching_records_are_set_aside_and_run_again(tmp_path):
    """Issue 17, finding 4: wrong types, non-UTF-8 bytes, another case's record under this case's
    name (its hash differs) and a record of another policy label never stop a rerun: they are
    moved to <store>.rejected.jsonl.gz, counted, and the episode runs again."""
    job = one_job(tmp_path)
    good = run_jobs([job], progress=False)[0]
    assert len(good.info["case_sha256"]) == 64
    data = good.to_dict()
    damaged = [
        {**data, "max_steps": "1"},
        {**data, "steps": {"0": 1}},
        {**data, "seed": "x"},
        {**data, "info": [1, 2]},
        {**data, "steps": [{**data["steps"][0], "step": True}]},
    ]
    copied = {**data, "info": {**data["info"], "case_sha256": "0" * 64}}  # another case's record renamed as this one
    relabelled = {**data, "info": {**data["info"], "policy": "random+analytic"}}
    body = b"".join(json.dumps(d).encode() + b"\n" for d in [*damaged, copied, relabelled]) + b'{"schema": 1, "episode_id": "\xff\xfe"}\n'
    job.store.write_bytes(gzip.compress(body))
    assert load_finished(job) is None  # never raises, takes none of them
    records = run_jobs([job], progress=False)
    summary = records.summary
    assert summary.invalid_lines == 6 and dict(summary.rerun) == {"mismatching record": 1}
    assert records[0].error is None and records[0].steps[0].timings != good.steps[0].timings  # run again
    rejected = gzip.decompress(EpisodeStore(job.store).rejected_path.read_bytes()).splitlines()
    assert len(rejected) == 8 and summary.set_aside == [EpisodeStore(job.store).rejected_path]
    assert [record_key(r) for r in EpisodeStore(job.store).read()] == [job.key]  # the store is clean again
    assert load_finished(job).to_dict() == records[0].to_dict()


def test_a_folder_at_a_stores_path_is_moved_aside_and_never_raises(tmp_path):
    """Issue 17, finding 4: a folder where the store should be."""
    job = one_job(tmp_path)
    job.store.mkdir(parents=True)
    (job.store / "x").write_text("not a record")
    assert load_finished(job) is None
    records = run_jobs([job], progress=False)
    assert records[0].error is None and job.store.is_file()
    assert (job.store.parent / (job.store.name + ".rejected-folder") / "x").read_text() == "not a record"
    assert any("was a folder" in note for note in records.summary.notes)


def test_a_changed_case_file_invalidates_its_record(tmp_path):
    """Issue 17, finding 4: a record counts only for the case file bytes it was played on; a
    record without a hash (written before hashes were kept) is still taken."""
    policy = PolicySpec.parse("heuristic+analytic")
    case = tmp_path / "cases" / "case-1.json"
    case.parent.mkdir()
    shutil.copy(case_files(shipped_cases() / CONDITION)[0], case)
    job = Job(policy, case, store_path(tmp_path / "episodes", policy), 1, {"condition": CONDITION})
    first = run_jobs([job], progress=False)[0]
    legacy = first.to_dict()
    del legacy["info"]["case_sha256"]
    job.store.write_bytes(gzip.compress(json.dumps(legacy).encode() + b"\n"))
    assert run_jobs([job], progress=False).summary.resumed == 1  # committed records have no hash
    run_jobs([job], progress=False)
    job.store.write_bytes(gzip.compress(lines_of(first)))
    case.write_text(case.read_text() + " ")  # the same scene, other bytes
    assert dict(run_jobs([job], progress=False).summary.rerun) == {"mismatching record": 1}


def test_the_printed_decision_masks_a_key_in_the_component_text():
    """issue 17, finding 1: `unveiler decide` prints the components it was given, never a key."""
    from unveiler.eval.demo import describe_decision, synthetic_decision

    obs, decision = synthetic_decision(0, 6, False, "heuristic", "analytic")
    text = describe_decision(obs, decision, "vlm[client=stub,api_key=sk-test-PRINTED99]", "analytic", 0)
    assert "sk-test-PRINTED99" not in text and "api_key=***" in text
