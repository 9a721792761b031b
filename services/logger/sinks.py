"""A recording's sinks set together with its default blueprint, without Rerun's per-call leak.

``RecordingStream.set_sinks(..., default_blueprint=bp)`` (rerun-sdk 0.41) builds a new blueprint
stream on every call, and none of them is ever freed: 2-3 MiB each here (``tests/test_logger_sinks.py``
measures it). The logger sets its sinks again for every new part of a long recording, so it grew
by that much per part (about 25 MiB per hour at the defaults: README, "Viewing a run in Rerun").
:class:`BlueprintSinks` keeps one blueprint stream for the recording's life and logs the blueprint
into it again whenever the sinks change: every part still begins with the blueprint, and the
memory stays flat. It uses what ``rerun.set_sinks`` uses underneath (``rerun.bindings``), so it is
tied to the pinned rerun-sdk version.
"""

from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb
from rerun import bindings
from rerun.recording_stream import RecordingStream


class BlueprintSinks:
    """``set(*sinks)``: the sinks of ``rec`` from now on, each sent ``blueprint`` as the default."""

    def __init__(self, rec: rr.RecordingStream, blueprint: rrb.Blueprint, application_id: str) -> None:
        self._rec = rec
        self._blueprint = blueprint
        self._stream = RecordingStream._from_native(bindings.new_blueprint(
            application_id=application_id, make_default=False, make_thread_default=False, default_enabled=True))
        self._stream.set_time("blueprint", sequence=0)

    def set(self, *sinks) -> None:
        """Replace every sink of the recording (the old ones are flushed and closed)."""
        memory = self._stream.memory_recording()  # a fresh memory sink: it receives the blueprint below
        self._blueprint._log_to_stream(self._stream)
        bindings.set_sinks(list(sinks), default_blueprint=memory.storage, recording=self._rec.to_native())
