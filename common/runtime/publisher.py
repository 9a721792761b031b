"""A declared Zenoh publisher of one message type, optionally latched for late joiners."""

from __future__ import annotations

from typing import TYPE_CHECKING

import zenoh

from common.wire import messages as msg
from common.wire.keys import ENCODING

if TYPE_CHECKING:
    from common.runtime.node import Node


def encoding_of(msg_type: type[msg.Message]) -> zenoh.Encoding:
    """``application/msgpack;clarkeflow/<Type>/v<version>``: the encoding of every message of a type."""
    return zenoh.Encoding(ENCODING).with_schema(f"clarkeflow/{msg_type.TYPE}/v{msg.SCHEMA_VERSION}")


class Latch:
    """Answers queries on ``key`` with the last payload held (a late joiner's catch-up)."""

    def __init__(self, session: zenoh.Session, key: str, msg_type: type[msg.Message]) -> None:
        self.key = key
        self._encoding = encoding_of(msg_type)
        self._last: bytes | None = None
        self._queryable = session.declare_queryable(key, self._on_query)

    def hold(self, message: msg.Message) -> None:
        """Serve ``message`` from now on."""
        self.hold_raw(msg.encode(message))

    def hold_raw(self, payload: bytes) -> None:
        self._last = payload

    def _on_query(self, query: zenoh.Query) -> None:
        with query:
            last = self._last
            if last is not None:
                query.reply(self.key, last, encoding=self._encoding)

    def undeclare(self) -> None:
        self._queryable.undeclare()


class Publisher:
    """A declared Zenoh publisher that encodes messages and stamps its source info on each;
    ``latched`` answers late joiners' queries with the last message published (a :class:`Latch`)."""

    def __init__(self, node: "Node", key: str, msg_type: type[msg.Message], *, realtime: bool,
                 latched: bool) -> None:
        self.key = key
        self._pub = node.session.declare_publisher(
            key, encoding=encoding_of(msg_type),
            priority=zenoh.Priority.REAL_TIME if realtime else zenoh.Priority.DATA,
            express=realtime, congestion_control=zenoh.CongestionControl.DROP)
        self._latch = Latch(node.session, key, msg_type) if latched else None
        self._id = self._pub.id
        self._sn = 0

    def put(self, message: msg.Message, extra: dict | None = None) -> bytes:
        """Encode and publish ``message`` (with ``extra`` fields beside the contract ones, which
        readers that do not know them ignore); returns the payload (to re-send it unchanged)."""
        payload = msg.encode(message, extra)
        self.put_raw(payload)
        return payload

    def put_raw(self, payload: bytes) -> None:
        """Publish ``payload`` with this publisher's source info (entity id, sample number): the
        receivers' owner rule (:mod:`common.runtime.owners`) tells its stream from any other."""
        if self._latch is not None:
            self._latch.hold_raw(payload)
        self._sn += 1
        self._pub.put(payload, source_info=zenoh.SourceInfo(self._id, self._sn))

    def undeclare(self) -> None:
        if self._latch is not None:
            self._latch.undeclare()
        self._pub.undeclare()
