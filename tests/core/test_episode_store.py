import gzip
import json

import pytest

from tests.core.test_records import make_episode
from unveiler.core.episode_store import EpisodeStore
from unveiler.core.records import EpisodeRecord, RecordError


def episode(name: str, max_steps: int = 15) -> EpisodeRecord:
    base = make_episode()
    return EpisodeRecord(name, base.seed, max_steps, base.steps, base.error, {"case": f"{name}.json"})


def ids(records):
    return [r.episode_id for r in records]


def test_appends_are_members_read_back_in_order(tmp_path):
    store = EpisodeStore(tmp_path / "runs" / "p.jsonl.gz")
    assert store.read() == [] and not store.exists()  # a missing store is empty
    store.append([episode("a")])
    store.append([episode("b"), episode("c")])
    contents = EpisodeStore(store.path).scan()  # a fresh reader
    assert ids(contents.records) == ["a", "b", "c"] and contents.members == 2 and contents.dropped_bytes == 0
    assert contents.records[0].to_dict() == episode("a").to_dict()  # lossless
    with gzip.open(store.path, "rt") as handle:  # plain gzip reads the members as one stream
        assert [json.loads(line)["episode_id"] for line in handle] == ["a", "b", "c"]
    again = episode("a", max_steps=6)
    store.append([again])
    assert store.index(lambda r: r.episode_id)["a"].max_steps == 6  # the last appended wins


def test_a_cut_off_append_is_dropped_on_read_and_repaired_on_append(tmp_path):
    path = tmp_path / "p.jsonl.gz"
    EpisodeStore(path).append([episode("a")])
    EpisodeStore(path).append([episode("b")])
    intact = path.read_bytes()
    EpisodeStore(path).append([episode("c")])
    member = path.read_bytes()[len(intact) :]
    # A kill at any byte of the last append loses that append only.
    for cut in (1, 10, len(member) // 2, len(member) - 1):
        path.write_bytes(intact + member[:cut])
        contents = EpisodeStore(path).scan()
        assert ids(contents.records) == ["a", "b"] and contents.dropped_bytes == cut and contents.valid_bytes == len(intact)
    store = EpisodeStore(path)
    store.append([episode("d")])  # cuts the torn member off first
    contents = EpisodeStore(path).scan()
    assert ids(contents.records) == ["a", "b", "d"] and contents.dropped_bytes == 0 and contents.members == 3
    # Garbage after the last member is an unreadable tail too.
    path.write_bytes(path.read_bytes() + b"not gzip")
    assert ids(EpisodeStore(path).read()) == ["a", "b", "d"]


def test_a_writer_notices_the_file_changed_under_it(tmp_path):
    path = tmp_path / "p.jsonl.gz"
    store = EpisodeStore(path)
    store.append([episode("a")])
    path.write_bytes(path.read_bytes() + b"\x1f\x8b\x08")  # another process left a torn member
    store.append([episode("b")])
    assert ids(EpisodeStore(path).read()) == ["a", "b"]


def test_compaction_is_one_smaller_member_with_every_record(tmp_path):
    path = tmp_path / "p.jsonl.gz"
    store = EpisodeStore(path)
    for name in ("c", "a", "b", "a"):
        store.append([episode(name)])
    appended = path.stat().st_size
    contents = store.compact(order=lambda r: r.episode_id)
    assert contents.members == 1 and ids(contents.records) == ["a", "a", "b", "c"]  # none dropped; a stable sort
    assert EpisodeStore(path).scan().members == 1 and ids(EpisodeStore(path).read()) == ["a", "a", "b", "c"]
    assert path.stat().st_size < appended / 2
    assert [p.name for p in tmp_path.iterdir()] == ["p.jsonl.gz"]  # the atomic rewrite left no temporary file
    store.append([episode("d")])  # appending after a compaction
    assert ids(EpisodeStore(path).read()) == ["a", "a", "b", "c", "d"]
    EpisodeStore(tmp_path / "none.jsonl.gz").compact()
    assert not (tmp_path / "none.jsonl.gz").exists()  # nothing to compact: no file made


def test_a_bad_record_in_an_intact_member_names_the_file(tmp_path):
    path = tmp_path / "p.jsonl.gz"
    EpisodeStore(path).append([episode("a")])
    path.write_bytes(path.read_bytes() + gzip.compress(b'{"schema": 99}\n'))
    with pytest.raises(RecordError, match=r"p\.jsonl\.gz, gzip member 2, line 1: .*schema 99"):
        EpisodeStore(path).read()
