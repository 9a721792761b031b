"""What a service core decided about one input: the messages to publish and the inputs to reject.

Cores (``MeasuredEncoder``, ``ControllerCore``, ``TrajectoryCore``, ``PlannerCore``, the sim's
``Plant`` intake, ``ExternalEncoderCore``) take decoded messages and return an :class:`Outcome`;
only the service loop touches Zenoh (it publishes ``publish`` and reports ``rejects`` on
``@errors``), so every core is tested without a session.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from common.wire.messages import Message


@dataclass(slots=True)
class Outcome:
    """``publish``: ``(output, message, extra)`` triples, ``output`` naming one of the service's
    publishers and ``extra`` the fields beside the contract ones (or None); ``rejects``:
    ``(reason, input_seq)`` pairs, one per rejected input; ``notes``: log lines."""

    publish: list[tuple[str, Message, dict[str, Any] | None]] = field(default_factory=list)
    rejects: list[tuple[str, int]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def put(self, output: str, message: Message, extra: dict[str, Any] | None = None) -> "Outcome":
        self.publish.append((output, message, extra))
        return self

    def reject(self, reason: str, input_seq: int = -1) -> "Outcome":
        self.rejects.append((reason, input_seq))
        return self

    def note(self, text: str) -> "Outcome":
        self.notes.append(text)
        return self
