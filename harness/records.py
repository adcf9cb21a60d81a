"""A run's per-episode records: one JSON object per line per episode, in one file per run.

    <run>/episodes.jsonl.gz    every finished episode of the run (written whole, at the end of a run)
    <run>/episodes.jsonl       the journal of a run under way: one line appended and flushed per episode

``python -m harness.evaluate`` appends each finished episode to the journal (its parent process
only, so there is one writer) and compacts the journal into the ``.gz`` when the run ends. A run
killed at any moment loses at most the episode being written: its torn last line is ignored on
reading and cut off before the next append. Reading takes the ``.gz`` and then the journal; a
later record of the same (env_id, seed) replaces an earlier one. The older layout, one
``<run>/episodes/<env_id>.<seed>.json`` per episode, is still read (first, so that anything newer
wins), and compacting folds it into the ``.gz`` and removes its files.

    python -m harness.records DIR [DIR ...]    compact each run folder (an older one converted)

Standard library only: it reads and compacts a run's records wherever the harness's runs were copied.
"""

from __future__ import annotations

import gzip
import io
import json
import os
import sys
import zlib
from pathlib import Path
from typing import Iterator

COMPACT = "episodes.jsonl.gz"
JOURNAL = "episodes.jsonl"
OLD = "episodes"          # the older layout: a folder of <env_id>.<seed>.json

Key = tuple[str, int]


def key(record: dict) -> Key:
    """(env_id, seed) of a record."""
    try:
        return str(record["env_id"]), int(record["seed"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"an episode record needs env_id and seed: {str(record)[:120]}") from exc


def _line(record: dict) -> bytes:
    key(record)
    return json.dumps(record, separators=(",", ":")).encode() + b"\n"


def _sync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:        # a platform without directory handles
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _repair(f) -> None:
    """Cut a torn last line off the journal open in ``f`` (``a+b``): keep it when it is whole
    JSON that only misses its newline."""
    end = f.seek(0, os.SEEK_END)
    if end == 0:
        return
    f.seek(end - 1)
    if f.read(1) == b"\n":
        return
    pos, tail = end, b""
    while pos > 0 and b"\n" not in tail:      # back to the last newline, a block at a time
        step = min(pos, 1 << 16)
        pos -= step
        f.seek(pos)
        tail = f.read(step) + tail
    cut = tail.rfind(b"\n") + 1                # 0: the whole journal is one torn line
    last = tail[cut:]
    try:
        whole = isinstance(json.loads(last), dict)
    except ValueError:
        whole = False
    if whole:
        f.write(b"\n")
    else:
        f.truncate(pos + cut)


def append(run: str | Path, record: dict) -> None:
    """Add one finished episode to ``run``'s journal, flushed to disk before it returns. One
    process writes a run's journal."""
    run = Path(run)
    run.mkdir(parents=True, exist_ok=True)
    path = run / JOURNAL
    line = _line(record)
    with open(path, "a+b") as f:    # appends go to the end, whatever was read
        _repair(f)
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def _parse(lines: Iterator[bytes], where: Path, torn_ok: bool) -> Iterator[dict]:
    for n, raw in enumerate(lines, 1):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw)
        except ValueError:
            rec = None
        if isinstance(rec, dict):
            yield rec
        elif torn_ok and not raw.endswith(b"\n"):   # the last line, torn by a kill: not recorded
            return
        else:
            raise ValueError(f"{where}: line {n} is not a JSON object")


def _read_compact(path: Path) -> Iterator[dict]:
    try:
        data = gzip.decompress(path.read_bytes())
    except (OSError, EOFError, zlib.error) as exc:
        raise ValueError(f"{path} is not a readable gzip file: {exc}") from exc
    yield from _parse(iter(io.BytesIO(data)), path, torn_ok=False)


def _read_journal(path: Path) -> Iterator[dict]:
    with open(path, "rb") as f:
        yield from _parse(iter(f), path, torn_ok=True)


def _read_old(run: Path) -> Iterator[dict]:
    for f in sorted((run / OLD).glob("*.json")):
        yield json.loads(f.read_text())


def load(run: str | Path) -> dict[Key, dict]:
    """Every record of ``run`` by (env_id, seed): the older per-episode files, then the
    ``.gz``, then the journal, a later one replacing an earlier one."""
    run = Path(run)
    out: dict[Key, dict] = {}
    sources = [_read_old(run)] if (run / OLD).is_dir() else []
    if (run / COMPACT).is_file():
        sources.append(_read_compact(run / COMPACT))
    if (run / JOURNAL).is_file():
        sources.append(_read_journal(run / JOURNAL))
    for source in sources:
        for rec in source:
            out[key(rec)] = rec
    return out


def read(run: str | Path) -> list[dict]:
    """Every record of ``run`` (see ``load``), in (env_id, seed) order."""
    return [rec for _, rec in sorted(load(run).items())]


def exists(run: str | Path) -> bool:
    """Whether ``run`` holds episode records in either layout."""
    run = Path(run)
    return (run / COMPACT).is_file() or (run / JOURNAL).is_file() or \
        ((run / OLD).is_dir() and any((run / OLD).glob("*.json")))


def _encode(lines: list[bytes]) -> bytes:
    buf = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buf, mtime=0) as z:   # the same records, the same bytes
        z.writelines(lines)
    return buf.getvalue()


def compact(run: str | Path) -> int | None:
    """Fold the journal (and the older per-episode files) into ``run``'s ``.gz``, written whole and
    read back before anything is removed; then remove the journal and the older files. Returns
    how many records the ``.gz`` holds, or None when there was nothing to fold in."""
    run = Path(run)
    journal, old = run / JOURNAL, run / OLD
    old_files = sorted(old.glob("*.json")) if old.is_dir() else []
    if not journal.exists() and not old_files:
        return None
    lines = [_line(rec) for rec in read(run)]
    path, tmp = run / COMPACT, run / (COMPACT + ".tmp")
    with open(tmp, "wb") as f:
        f.write(_encode(lines))
        f.flush()
        os.fsync(f.fileno())
    # never remove a record that the new file does not give back, byte for byte
    if gzip.decompress(tmp.read_bytes()) != b"".join(lines) or len(list(_read_compact(tmp))) != len(lines):
        tmp.unlink()
        raise RuntimeError(f"{tmp} does not read back as the {len(lines)} records of {run}")
    tmp.replace(path)
    _sync_dir(run)
    journal.unlink(missing_ok=True)
    for f in old_files + (sorted(old.glob("*.tmp")) if old_files else []):   # .tmp: the older writer's torn ones
        f.unlink()
    if old.is_dir() and not any(old.iterdir()):
        old.rmdir()
    return len(lines)


def main(argv: list[str] | None = None) -> int:
    runs = sys.argv[1:] if argv is None else argv
    if not runs or any(a.startswith("-") for a in runs):
        print(__doc__, file=sys.stderr)
        return 2
    for run in runs:
        n = compact(run)
        print(f"{run}: " + ("nothing to compact" if n is None else f"{n} records in {Path(run) / COMPACT}"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
