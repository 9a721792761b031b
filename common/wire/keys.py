"""The key contract (README, "Keys"): key builders, parsing a key back, and the message type a key carries.

``clarke/<robot>/...`` for data, ``clarke/<robot>/@alive|@status|@errors/<service>[/<k>]`` for the
administration space. No Zenoh here: keys are plain strings.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.wire import messages as msg

DEFAULT_ROBOT = "demo"
ENCODING = "application/msgpack"
"""Zenoh encoding of every message; the schema suffix is ``clarkeflow/<Type>/v<version>``."""


@dataclass(frozen=True)
class Keys:
    """Builders for the contract keys of one robot (ARCHITECTURE.md, "Keys")."""

    robot: str = DEFAULT_ROBOT

    @property
    def root(self) -> str:
        return f"clarke/{self.robot}"

    @property
    def clock(self) -> str:
        return f"{self.root}/clock"

    @property
    def plan(self) -> str:
        return f"{self.root}/plan"

    def seg(self, k: int | str, leaf: str) -> str:
        return f"{self.root}/seg/{k}/{leaf}"

    def goal(self, k: int | str) -> str:
        return self.seg(k, "goal")

    def setpoint(self, k: int | str) -> str:
        return self.seg(k, "setpoint")

    def external_setpoint(self, k: int | str) -> str:
        return self.seg(k, "external/setpoint")

    def source(self, k: int | str) -> str:
        return self.seg(k, "source")

    def measured(self, k: int | str) -> str:
        return self.seg(k, "measured")

    def command(self, k: int | str) -> str:
        return self.seg(k, "command")

    def joints_command(self, k: int | str) -> str:
        return self.seg(k, "joints/command")

    def joints_measured(self, k: int | str) -> str:
        return self.seg(k, "joints/measured")

    def joints_external(self, k: int | str) -> str:
        return self.seg(k, "joints/external")

    def _admin(self, space: str, service: str, segment: int | None) -> str:
        base = f"{self.root}/{space}/{service}"
        return base if segment is None else f"{base}/{segment}"

    def alive(self, service: str = "**", segment: int | None = None) -> str:
        return self._admin("@alive", service, segment)

    def status(self, service: str = "**", segment: int | None = None) -> str:
        return self._admin("@status", service, segment)

    def errors(self, service: str = "**", segment: int | None = None) -> str:
        return self._admin("@errors", service, segment)

    @staticmethod
    def segment_of(key: str) -> int | None:
        """Segment index ``k`` of a ``.../seg/<k>/...`` key, else None."""
        parts = str(key).split("/")
        try:
            return int(parts[parts.index("seg") + 1])
        except (ValueError, IndexError):
            return None


def service_id(service: str, segment: int | None) -> str:
    """Human name of a service instance: ``controller/2`` or ``sim``."""
    return service if segment is None else f"{service}/{segment}"


_LEAF_TYPES: dict[str, type[msg.Message]] = {
    "clock": msg.Tick, "plan": msg.Plan, "goal": msg.Clarke, "setpoint": msg.Setpoint,
    "external/setpoint": msg.Setpoint, "source": msg.Source, "measured": msg.Clarke,
    "command": msg.Clarke, "joints/command": msg.Joints, "joints/measured": msg.Joints,
    "joints/external": msg.Joints,
}


def key_kind(key: str) -> tuple[str, int | None]:
    """Split a contract key into its kind and segment.

    ``clarke/demo/seg/2/joints/command`` -> ``("joints/command", 2)``; ``clarke/demo/clock`` ->
    ``("clock", None)``; ``clarke/demo/@status/controller/1`` -> ``("@status", 1)``.
    """
    parts = str(key).split("/")[2:]
    if parts and parts[0] == "seg" and len(parts) >= 3:
        try:
            return "/".join(parts[2:]), int(parts[1])
        except ValueError:
            return "/".join(parts[2:]), None
    if parts and parts[0].startswith("@"):
        seg = parts[-1] if len(parts) >= 3 else None
        return parts[0], int(seg) if seg is not None and seg.isdigit() else None
    return "/".join(parts), None


SHARED_KINDS = frozenset({"goal", "plan", "source"})
"""Key kinds several publishers share by design (goals: the planner, ``clarkeflow goto``, an
operator; the plan: a restarted trajectory generator; the source selection: any operator tool).
Every other key carries one publisher's stream (:mod:`common.runtime.owners`)."""


def is_shared(key: str) -> bool:
    """Whether ``key`` (a contract key or key expression) is of a :data:`SHARED_KINDS` kind."""
    return key_kind(key)[0] in SHARED_KINDS


def message_type(kind: str) -> type[msg.Message] | None:
    """The message type a key kind carries (see :func:`key_kind`), or None if unknown."""
    if kind == "@status":
        return msg.Status
    if kind == "@errors":
        return msg.Error
    return _LEAF_TYPES.get(kind)
