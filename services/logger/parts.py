"""The logger's files: numbered parts of one recording, the write-ahead journal, crash recovery.

A recording at ``PATH`` (``out/run.rrd``) is one or more *parts*: ``PATH`` itself (part 0), then
``out/run.1.rrd``, ``out/run.2.rrd``, ... Every part is a complete ``.rrd`` of the same recording id
(static data and blueprint included, ``rerun rrd verify`` passes); together they hold every row.
A new part starts when the current one reaches ``--rrd-max-mb`` or ``--rrd-rotate-s`` and after a
crash (a restarted logger never writes into its predecessor's file).

The journal (``out/.run.rrd.journal``) holds the raw samples (key, payload) that reached the logger
since its last file flush: appended on every poll, before the samples are decoded; emptied once
the rows made from them are on disk. A logger killed with SIGKILL leaves a part without its
footer and a journal; the restarted logger (``CLARKEFLOW_RESTART`` > 0, set by ``clarkeflow up``):

1. reads the newest part's recording id and, per entity, the newest tick it holds (``floors``);
2. finalises every part without a footer with ``rerun rrd optimize`` (adds the footer, compacts);
3. replays the journal, then writes on into the next part, never a row at or before an entity's
   floor (no duplicate rows), under the same recording id.

No Zenoh, no Rerun SDK here: files, msgpack and the ``rerun`` command line.
"""

from __future__ import annotations

import collections
import os
import re
import subprocess
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

from common.runtime.cli import RESTART_ENV  # noqa: F401 (set by the supervisor: restarts of this process)

FINALIZE_TIMEOUT_S = 120.0


def part_path(base: Path, n: int) -> Path:
    """Part ``n`` of the recording at ``base``: ``base`` itself for 0, else ``<stem>.<n><suffix>``."""
    base = Path(base)
    return base if n == 0 else base.with_name(f"{base.stem}.{n}{base.suffix}")


def part_number(base: Path, path: Path) -> int | None:
    """The part number of ``path`` in the recording at ``base``, None if it is not one of its parts."""
    base, path = Path(base), Path(path)
    if path.name == base.name:
        return 0
    m = re.fullmatch(rf"{re.escape(base.stem)}\.(\d+){re.escape(base.suffix)}", path.name)
    return int(m.group(1)) if m and path.parent == base.parent else None


def existing_parts(base: Path) -> list[Path]:
    """The parts of the recording at ``base`` that exist, in part order."""
    base = Path(base)
    if not base.parent.is_dir():
        return []
    found = [(n, p) for p in base.parent.iterdir() if (n := part_number(base, p)) is not None and p.is_file()]
    return [p for _, p in sorted(found)]


def journal_path(base: Path) -> Path:
    base = Path(base)
    return base.with_name(f".{base.name}.journal")


def rerun_cli() -> Path:
    """The ``rerun`` executable shipped in the rerun-sdk wheel."""
    import rerun_cli as pkg

    return Path(pkg.__file__).parent / "rerun"


class Journal:
    """Append-only log of raw samples (msgpack ``[key, payload]`` frames), emptied by :meth:`clear`.

    Unbuffered: after :meth:`append` returns the bytes are in the kernel's page cache, so they
    survive the process being killed (not a power cut, like the ``.rrd`` itself).

    :meth:`clear` keeps the last ``keep`` appends (one per poll, ~20 ms each): rows derived from two
    messages (the tracking error, a robot pose needing every segment) may still wait for their
    other half when the rest is flushed; replayed, those halves complete them again, and the rows
    the file already has are skipped by the floors.
    """

    def __init__(self, path: Path, keep: int = 2) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb", buffering=0)
        self._recent: collections.deque[bytes] = collections.deque(maxlen=keep)
        self.bytes = 0

    def append(self, frames: list[tuple[str, bytes]]) -> None:
        if frames:
            data = b"".join(msgpack.packb((key, payload), use_bin_type=True) for key, payload in frames)
            self._file.write(data)
            self._recent.append(data)
            self.bytes += len(data)

    def clear(self) -> None:
        """Everything appended so far is in the recording: forget it, but for the last appends."""
        self._file.truncate(0)
        self._file.seek(0)
        tail = b"".join(self._recent)
        self._file.write(tail)
        self.bytes = len(tail)

    def close(self, remove: bool) -> None:
        self._file.close()
        if remove:
            self.path.unlink(missing_ok=True)

    @staticmethod
    def read(path: Path) -> list[tuple[str, bytes]]:
        """The frames of a journal; a frame cut off by a kill (the last one) is dropped."""
        path = Path(path)
        if not path.exists():
            return []
        unpacker = msgpack.Unpacker(raw=False, max_buffer_size=0)
        unpacker.feed(path.read_bytes())
        frames = []
        try:
            for frame in unpacker:
                if isinstance(frame, list) and len(frame) == 2 and isinstance(frame[0], str) \
                        and isinstance(frame[1], bytes):
                    frames.append((frame[0], frame[1]))
        except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError):
            pass  # garbage after a torn write: keep what came before
        return frames


def has_footer(path: Path) -> bool:
    """Whether ``path`` ends with an RRD footer (what ``rerun rrd verify`` requires)."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        RrdReader(str(path))
    return not any("no footer" in str(w.message) for w in caught)


def finalize(path: Path) -> Path | None:
    """Give a part without a footer its footer (``rerun rrd optimize``, which also compacts its chunks).

    A part cut off by a kill in the middle of a write is read up to its last whole message. Should
    that fail, the readable rest is kept (``--continue-on-error``) and the original file moves to
    ``<name>.orphan`` (returned), so nothing is deleted and every ``.rrd`` left verifies. The file is
    replaced only once the new one is complete."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.finalize")
    errors = []
    for lenient in (False, True):
        cmd = [str(rerun_cli()), "rrd", "optimize", *(["--continue-on-error"] if lenient else []), str(path),
               "-o", str(tmp)]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=FINALIZE_TIMEOUT_S)
        if proc.returncode == 0 and tmp.exists():
            kept = None
            if lenient:
                kept = path.with_name(f"{path.name}.orphan")
                os.replace(path, kept)
            os.replace(tmp, path)
            return kept
        errors.append(f"({proc.returncode}) {proc.stderr.strip()[-300:]}")
        tmp.unlink(missing_ok=True)
    raise RuntimeError(f"rerun rrd optimize {path} failed: {'; '.join(errors)}")


def newest_ticks(path: Path) -> tuple[str | None, dict[str, int]]:
    """(recording id, {entity: newest ``tick``}) of a part; entities without the leading ``/``, the
    3D robot's drawings folded into their column entity (``robot/measured/disks`` -> ``robot/measured``)."""
    from services.logger.read import read_recording

    rec = read_recording(path, parts=False)
    floors: dict[str, int] = {}
    for entity, chunks in rec.temporal.items():
        key = column_entity(entity)
        for c in chunks:
            rb = c.to_record_batch()
            if "tick" in rb.schema.names and rb.num_rows:
                newest = max(t for t in rb.column("tick").to_pylist() if t is not None)
                floors[key] = max(floors.get(key, newest), newest)
    return (rec.recording_ids[0] if rec.recording_ids else None), floors


def column_entity(entity: str) -> str:
    """The :class:`~services.logger.rows.Columns` entity (below the root) a written entity comes from."""
    parts = entity.strip("/").split("/")
    rest = parts[1:]  # drop the root (<robot>)
    if rest[:1] == ["robot"] and len(rest) >= 2:
        return "/".join(rest[:2])
    return "/".join(rest)


@dataclass
class Recovered:
    """What a restarted logger takes over from its predecessor (see the module docstring)."""

    recording_id: str | None = None
    floors: dict[str, int] = field(default_factory=dict)
    replay: list[tuple[str, bytes]] = field(default_factory=list)
    next_part: int = 0
    finalized: list[Path] = field(default_factory=list)
    orphans: list[Path] = field(default_factory=list)


def recover(base: Path, say=lambda text: None) -> Recovered:
    """Take over the files of a logger that was killed while writing ``base`` (see the module docstring)."""
    base = Path(base)
    parts = existing_parts(base)
    out = Recovered(replay=Journal.read(journal_path(base)))
    if not parts:
        return out
    out.next_part = part_number(base, parts[-1]) + 1
    for p in parts[-2:]:  # a kill right after a rotation leaves the newest rows in the part before
        rid, floors = newest_ticks(p)
        out.recording_id = rid or out.recording_id
        for e, t in floors.items():
            out.floors[e] = max(out.floors.get(e, t), t)
    for p in parts:
        if not has_footer(p):
            kept = finalize(p)
            out.finalized.append(p)
            if kept is not None:
                out.orphans.append(kept)
                say(f"{p} was damaged: what could be read is kept in it, the original in {kept}")
    say(f"took over {len(parts)} part(s) of recording {out.recording_id} ({len(out.finalized)} finalised), "
        f"{len(out.replay)} journalled samples; writing on into {part_path(base, out.next_part)}")
    return out


def clean(base: Path) -> None:
    """A fresh recording owns ``base``: remove its numbered parts and journal left by an earlier run
    (``base`` itself is overwritten)."""
    base = Path(base)
    for p in existing_parts(base):
        if p != base:
            p.unlink()
    journal_path(base).unlink(missing_ok=True)
