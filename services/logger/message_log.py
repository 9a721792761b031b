"""The logger's message log: every sample it received, raw, with its publisher and arrival time.

``clarkeflow logger --messages PATH`` appends to ``PATH``, on every poll of its subscriptions, one
msgpack frame per poll that took samples::

    [t, seen_until, [[key, source, payload], ...]]

- ``t``: the logger's monotonic clock (s) when the poll started; every sample of the frame arrived
  by then;
- ``seen_until``: when the poll before it started (every sample that arrived earlier had been
  taken): what the one-publisher rule needs (:meth:`common.runtime.owners.KeyOwners.admit`);
- ``source``: ``[zid, eid]`` from the sample's Zenoh source info (zid in hex), nil without it;
- ``payload``: the bytes as published (msgpack of a clarkeflow message, or whatever was sent).

Only PUT samples of ``clarke/<robot>/**`` from other sessions and of the ``@status``/``@errors``
spaces: what a live :class:`services.tools.recorder.Recorder` subscribes to. The file is
unbuffered like the journal (:mod:`services.logger.parts`): a SIGKILLed logger leaves every frame
it wrote; a restarted one appends. ``clarkeflow demo`` builds its summary from it
(:meth:`services.tools.recorder.MessageStore.from_log`), so the demo needs no second subscriber to
every stream.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import msgpack
import zenoh

from common.runtime.owners import ANONYMOUS, Source, source_of

ZIDS = 1024
"""Zenoh ids whose hex form is remembered (formatting one costs more than packing a sample)."""


class MessageLog:
    """Appends poll frames to ``path``: a new file, or with ``append`` (a restarted logger) after the
    last whole frame of the file (a frame its killed predecessor tore is cut off first)."""

    def __init__(self, path: Path, append: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "r+b" if append and self.path.exists() else "wb", buffering=0)
        if append:
            self._file.truncate(whole_frames_length(self._file.read()))
            self._file.seek(0, 2)
        self._packer = msgpack.Packer(use_bin_type=True)
        self._zids: dict[zenoh.ZenohId, str] = {}
        self.samples = 0

    def source(self, sample: zenoh.Sample) -> list | None:
        """``[zid, eid]`` of the sample's publisher (:func:`~common.runtime.owners.source_of`), None
        without source info."""
        source = source_of(sample)
        if source == ANONYMOUS:
            return None
        zid = self._zids.get(source[0])
        if zid is None:
            zid = str(source[0])
            if len(self._zids) < ZIDS:
                self._zids[source[0]] = zid
        return [zid, source[1]]

    def append(self, t: float, seen_until: float, samples: list[list]) -> None:
        """One poll's ``[key, source, payload]`` samples, taken at ``t`` (see the module docstring)."""
        if samples:
            self._file.write(self._packer.pack([t, seen_until, samples]))
            self.samples += len(samples)

    def close(self) -> None:
        self._file.close()


def whole_frames_length(data: bytes) -> int:
    """The length of the longest prefix of ``data`` made of whole msgpack frames."""
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=0)
    unpacker.feed(data)
    end = 0
    try:
        for _ in unpacker:
            end = unpacker.tell()
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError):
        pass
    return end


def read_message_log(path: str | Path) -> Iterator[tuple[float, float, str, Source, bytes]]:
    """(t, seen_until, key, source, payload) of every sample in the log, in arrival order; source is
    ``(zid, eid)`` or :data:`~common.runtime.owners.ANONYMOUS`. A frame cut off by a kill (the
    last one) ends the log; a frame of another shape is skipped."""
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=0)
    unpacker.feed(Path(path).read_bytes())
    try:
        for frame in unpacker:
            if not (isinstance(frame, list) and len(frame) == 3 and isinstance(frame[2], list)):
                continue
            t, seen_until, samples = frame
            for sample in samples:
                if isinstance(sample, list) and len(sample) == 3 and isinstance(sample[0], str) \
                        and isinstance(sample[2], bytes):
                    key, source, payload = sample
                    yield t, seen_until, key, (ANONYMOUS if source is None else tuple(source)), payload
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError):
        return  # garbage after a torn write: keep what came before
