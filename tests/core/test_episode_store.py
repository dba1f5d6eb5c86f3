import gzip
import json
import os
import subprocess
import sys

import pytest

from tests.core.test_records import make_episode
from unveiler.core.episode_store import EpisodeStore, StoreBusyError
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


def test_members_longer_than_one_feed_are_read_and_cut_offs_in_them_dropped(tmp_path):
    # A member of ~100 kB (random hex) spans several of scan()'s doubling feeds.
    path = tmp_path / "p.jsonl.gz"
    big = EpisodeRecord("big", 1, 15, (), None, {"case": "big.json", "noise": os.urandom(100_000).hex()})
    EpisodeStore(path).append([episode("a")])
    intact = path.stat().st_size  # where "a"'s member ends
    EpisodeStore(path).append([big])
    big_member = path.stat().st_size - intact
    EpisodeStore(path).append([episode("b")])
    contents = EpisodeStore(path).scan()
    assert ids(contents.records) == ["a", "big", "b"] and contents.members == 3 and contents.records[1].info == big.info
    data = path.read_bytes()
    assert big_member > (1 << 14) * 3
    for cut in (1, 1 << 14, (1 << 14) * 3 + 5, big_member - 1):  # inside the big member, at and across feed boundaries
        path.write_bytes(data[: intact + cut])
        contents = EpisodeStore(path).scan()
        assert ids(contents.records) == ["a"] and contents.valid_bytes == intact and contents.dropped_bytes == cut


def test_a_second_writer_is_refused_while_one_holds_the_store(tmp_path):
    path = tmp_path / "p.jsonl.gz"
    first, second = EpisodeStore(path), EpisodeStore(path)
    with first.writing():
        first.append([episode("a")])  # the holder's own writes reuse its lock
        assert first.lock_path.exists()
        for write in (lambda: second.append([episode("b")]), second.compact, lambda: second.writing().__enter__()):
            with pytest.raises(StoreBusyError, match=r"episode store .*p\.jsonl\.gz is being written by another run"):
                write()
        assert ids(second.read()) == ["a"]  # reading needs no lock
        # Another process is refused the same way.
        code = f"from unveiler.core.episode_store import EpisodeStore; EpisodeStore({str(path)!r}).compact()"
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert result.returncode != 0 and "StoreBusyError" in result.stderr and "another run" in result.stderr
    # Released on leaving the block (and the lock file removed): the other writer may go on.
    second.append([episode("b")])
    assert ids(first.read()) == ["a", "b"] and [p.name for p in tmp_path.iterdir()] == ["p.jsonl.gz"]


def test_a_lenient_scan_returns_invalid_lines_and_they_can_be_set_aside(tmp_path):
    """Issue 17, finding 4: wrong types and non-UTF-8 bytes are returned as rejected lines by
    scan(strict=False) (strict still raises), kept by set_aside and taken out by rewrite."""
    path = tmp_path / "p.jsonl.gz"
    EpisodeStore(path).append([episode("a")])
    good = episode("b").to_dict()
    bad = [
        json.dumps({**good, "max_steps": "15"}).encode(),
        json.dumps({**good, "seed": 1.5}).encode(),
        json.dumps({**good, "info": "x"}).encode(),
        json.dumps({**good, "steps": "none"}).encode(),
        json.dumps({**good, "episode_id": 7}).encode(),
        b'{"schema": 1, "episode_id": "\xff"}',
    ]
    path.write_bytes(path.read_bytes() + gzip.compress(b"\n".join(bad) + b"\n"))
    EpisodeStore(path).append([episode("c")])
    with pytest.raises(RecordError, match="gzip member 2, line 1: .*'max_steps' must be an integer"):
        EpisodeStore(path).scan()
    store = EpisodeStore(path)
    contents = store.scan(strict=False)
    assert ids(contents.records) == ["a", "c"] and [r.line for r in contents.rejected] == bad
    assert all("gzip member 2, line" in r.reason for r in contents.rejected)
    aside = store.set_aside([r.line for r in contents.rejected])
    assert aside == tmp_path / "p.rejected.jsonl.gz" and gzip.decompress(aside.read_bytes()).splitlines() == bad
    store.rewrite(contents.records)
    assert ids(EpisodeStore(path).read()) == ["a", "c"] and EpisodeStore(path).scan().members == 1
    assert EpisodeStore(path).rejected_path == aside
