"""A declared Zenoh publisher of one message type, optionally latched for late joiners."""

from __future__ import annotations

from typing import TYPE_CHECKING

import zenoh

from common.wire import messages as msg
from common.wire.keys import ENCODING

if TYPE_CHECKING:
    from common.runtime.node import Node


class Publisher:
    """A declared Zenoh publisher that encodes messages; ``latched`` answers late joiners' queries."""

    def __init__(self, node: "Node", key: str, msg_type: type[msg.Message], *, realtime: bool,
                 latched: bool) -> None:
        self.key = key
        self._type = msg_type
        encoding = zenoh.Encoding(ENCODING).with_schema(f"clarkeflow/{msg_type.TYPE}/v{msg.SCHEMA_VERSION}")
        self._encoding = encoding
        self._pub = node.session.declare_publisher(
            key, encoding=encoding,
            priority=zenoh.Priority.REAL_TIME if realtime else zenoh.Priority.DATA,
            express=realtime, congestion_control=zenoh.CongestionControl.DROP)
        self._last: bytes | None = None
        self._queryable = None
        if latched:
            self._queryable = node.session.declare_queryable(key, self._on_query)

    def put(self, message: msg.Message) -> bytes:
        payload = msg.encode(message)
        self.put_raw(payload)
        return payload

    def put_raw(self, payload: bytes) -> None:
        self._last = payload
        self._pub.put(payload)

    def _on_query(self, query: zenoh.Query) -> None:
        with query:
            last = self._last
            if last is not None:
                query.reply(self.key, last, encoding=self._encoding)

    def undeclare(self) -> None:
        if self._queryable is not None:
            self._queryable.undeclare()
        self._pub.undeclare()
