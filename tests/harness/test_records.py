"""A run's episode records in one file (harness.records): appended to a journal as episodes end,
compacted into episodes.jsonl.gz, read back with a later record of an episode replacing an earlier
one; a torn last line is not a record; an older run's episodes/*.json are read and converted."""

import gzip
import json

import pytest

from harness import records


def _rec(env="CBF-PutIntoBin-v1", seed=10000, **kw):
    return {"env_id": env, "seed": seed, "score": 1.0, "sub_skills": {"put_into_bin": True}, "plan": [["a", ["b"]]],
            "instruction": "put the cube — into the bin", **kw}


def test_append_read_compact_round_trip(tmp_path):
    run = tmp_path / "run"
    recs = [_rec(seed=s, score=s / 10) for s in (10002, 10000, 10001)] + [_rec("CBF-StackCube-v1", 10000)]
    for r in recs:
        records.append(run, r)
    assert (run / "episodes.jsonl").read_bytes().count(b"\n") == 4 and not (run / "episodes.jsonl.gz").exists()
    by_key = {(r["env_id"], r["seed"]): r for r in recs}
    assert records.load(run) == by_key and records.exists(run)
    assert records.read(run) == [by_key[k] for k in sorted(by_key)]
    assert records.compact(run) == 4
    assert sorted(p.name for p in run.iterdir()) == ["episodes.jsonl.gz"]    # the journal folded in
    lines = gzip.decompress((run / "episodes.jsonl.gz").read_bytes()).splitlines()
    assert [json.loads(x) for x in lines] == records.read(run) == [by_key[k] for k in sorted(by_key)]
    assert records.compact(run) is None                                      # nothing new: untouched
    # a later run: a new record of one episode replaces the old one, in the journal and once compacted
    records.append(run, _rec(seed=10000, score=0.5))
    records.append(run, _rec(seed=10003))
    assert records.load(run)[("CBF-PutIntoBin-v1", 10000)]["score"] == 0.5 and len(records.load(run)) == 5
    before = records.read(run)
    assert records.compact(run) == 5 and records.read(run) == before
    first = (run / "episodes.jsonl.gz").read_bytes()
    records.append(run, records.read(run)[0])                                # the same records, the same bytes
    records.compact(run)
    assert (run / "episodes.jsonl.gz").read_bytes() == first
    assert not records.exists(tmp_path / "none") and records.load(tmp_path / "none") == {}
    with pytest.raises(ValueError, match="env_id and seed"):
        records.append(run, {"score": 1.0})


def test_a_torn_last_line_is_not_a_record(tmp_path):
    """A run killed inside a record's write: reading skips the torn line, the next append cuts it
    off, and a whole last record that only missed its newline is kept."""
    run = tmp_path / "run"
    for s in (10000, 10001):
        records.append(run, _rec(seed=s))
    journal = run / "episodes.jsonl"
    whole = journal.read_bytes()
    line = json.dumps(_rec(seed=10002)).encode()
    for cut in (1, len(line) // 2, len(line) - 1):
        journal.write_bytes(whole + line[:cut])
        assert sorted(records.load(run)) == [("CBF-PutIntoBin-v1", 10000), ("CBF-PutIntoBin-v1", 10001)]
    records.append(run, _rec(seed=10003))                                    # the torn tail cut off first
    assert journal.read_bytes() == whole + json.dumps(_rec(seed=10003), separators=(",", ":")).encode() + b"\n"
    assert [k[1] for k in records.load(run)] == [10000, 10001, 10003]
    journal.write_bytes(whole + line)                                        # whole, no newline: kept
    assert [k[1] for k in sorted(records.load(run))] == [10000, 10001, 10002]
    records.append(run, _rec(seed=10003))
    assert [k[1] for k in sorted(records.load(run))] == [10000, 10001, 10002, 10003]
    journal.write_bytes(line[:7])                                            # killed in the first write
    assert records.load(run) == {}
    records.append(run, _rec(seed=10004))
    assert list(records.load(run)) == [("CBF-PutIntoBin-v1", 10004)]
    journal.write_bytes(whole + "é".encode()[:1])                           # torn inside a character
    assert len(records.load(run)) == 2
    assert records.compact(run) == 2 and len(records.read(run)) == 2
    # a bad line that is not the last is no torn write: refused, never dropped in silence
    journal.write_bytes(b"{not json\n" + whole)
    with pytest.raises(ValueError, match="line 1 is not a JSON object"):
        records.load(run)


def test_the_older_layout_is_read_and_converted(tmp_path):
    run = tmp_path / "old"
    (run / "episodes").mkdir(parents=True)
    recs = {(e, s): _rec(e, s, score=s % 3 / 2) for e in ("CBF-PutIntoBin-v1", "CBF-StackCube-v1")
            for s in (9999, 10000, 10001)}
    for (e, s), r in recs.items():
        (run / "episodes" / f"{e}.{s}.json").write_text(json.dumps(r))
    (run / "episodes" / "CBF-StackCube-v1.10002.tmp").write_text('{"env_id": "CBF-St')   # the old writer's torn one
    (run / "videos").mkdir()
    (run / "summary.json").write_text("{}")
    assert records.exists(run) and records.load(run) == recs
    records.append(run, _rec("CBF-StackCube-v1", 10000, score=0.25))        # newer than the old file: wins
    recs[("CBF-StackCube-v1", 10000)] = _rec("CBF-StackCube-v1", 10000, score=0.25)
    assert records.load(run) == recs
    assert records.main([str(run)]) == 0
    assert sorted(p.name for p in run.iterdir()) == ["episodes.jsonl.gz", "summary.json", "videos"]
    assert records.load(run) == recs and records.read(run) == [recs[k] for k in sorted(recs)]
    assert records.main([]) == 2
