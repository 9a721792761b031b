"""``clarkeflow inject``: example external client streaming the joints of another robot design.

The kind of script a user of another framework writes to drive a clarkeflow robot. It knows
nothing of Clarke coordinates: it is "robot A", a three-tendon segment with tendons at psi = 90,
-30 and 210 degrees, d = 8 mm, and it streams A's joint values ``rho_i = d phi cos(theta -
psi_i)`` for a circle of bending planes (constant bending angle ``--phi``, the plane ``theta``
turning once per ``--period`` seconds) at ``--rate`` Hz on wall time. It selects the external
source of each ``--segment`` through the ``source`` key once streaming has begun, streams for
``--seconds`` and switches back to the trajectory source at the end (also on SIGINT/SIGTERM),
then exits 0. The external encoder (``clarkeflow encoder --segment K --external``) transcodes the
stream to the segment's own design.

It imports only zenoh, msgpack and the standard library, no ``common``: the wire format is the
whole interface. A message on ``clarke/<robot>/seg/<k>/joints/external`` is a msgpack map::

    {"v": 1, "seq": int, "t": float (sender clock, s, increasing), "stamp_ns": int (optional),
     "q": [n floats, m, positive = shortening],
     "layout": {"psi": [n floats, rad], "d": [n floats, m]},      # optional if configured
     "q_dot": [n floats, m/s]}                                     # optional (--q-dot)

and the source switch on ``clarke/<robot>/seg/<k>/source`` is ``{"v": 1, "source": "external"}``
or ``"trajectory"``. :func:`readme_client` is the minimal version shown in the README.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
import tomllib

import msgpack
import zenoh

SCHEMA_VERSION = 1
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_ROBOT = "demo"
ROBOT_A_PSI_DEG = (90.0, -30.0, 210.0)
"""Robot A's tendon angles, degrees (the design this client pretends to be)."""
ROBOT_A_D_M = 0.008
"""Robot A's tendon distance from the centre line, m."""
LEAD_IN_S = 0.1
"""Stream this long before selecting the external source (the encoder has a velocity by then)."""
SWITCH_REPEATS = 3
"""The source message is sent this many times, 0.1 s apart (idempotent; survives one lost put)."""


def robot_a_layout() -> dict[str, list[float]]:
    """Robot A's layout as sent on the wire: ``{psi: [rad], d: [m]}``."""
    return {"psi": [math.radians(a) for a in ROBOT_A_PSI_DEG], "d": [ROBOT_A_D_M] * len(ROBOT_A_PSI_DEG)}


def robot_a_joints(phi: float, theta: float, theta_dot: float = 0.0) -> tuple[list[float], list[float]]:
    """Robot A's joint values (m) and rates (m/s) for bending angle ``phi`` in plane ``theta``.

    ``rho_i = d phi cos(theta - psi_i)`` (constant curvature, positive = shortening), and its time
    derivative for a plane turning at ``theta_dot`` (rad/s) with constant ``phi``.
    """
    psi = robot_a_layout()["psi"]
    q = [ROBOT_A_D_M * phi * math.cos(theta - p) for p in psi]
    q_dot = [-ROBOT_A_D_M * phi * theta_dot * math.sin(theta - p) for p in psi]
    return q, q_dot


def joints_message(seq: int, t: float, q: list[float], q_dot: list[float] | None = None) -> bytes:
    """msgpack bytes of a ``Joints v1`` message with robot A's layout."""
    m = {"v": SCHEMA_VERSION, "seq": seq, "t": t, "stamp_ns": time.time_ns(), "q": q, "layout": robot_a_layout()}
    if q_dot is not None:
        m["q_dot"] = q_dot
    return msgpack.packb(m, use_bin_type=True)


def source_message(source: str) -> bytes:
    """msgpack bytes of a ``Source v1`` message (``"trajectory"`` or ``"external"``)."""
    return msgpack.packb({"v": SCHEMA_VERSION, "source": source}, use_bin_type=True)


def tls_files(secure_dir: str, identity: str) -> dict[str, str]:
    """The keystore files of ``identity`` (``ca.pem``, ``<identity>.pem``, ``<identity>.key``), checked
    to exist and be readable; raises SystemExit naming the file otherwise."""
    files = {"root_ca_certificate": os.path.join(secure_dir, "ca.pem"),
             "connect_certificate": os.path.join(secure_dir, f"{identity}.pem"),
             "connect_private_key": os.path.join(secure_dir, f"{identity}.key")}
    for path in files.values():
        try:
            with open(path, "rb"):
                pass
        except OSError as e:
            raise SystemExit(f"clarkeflow inject: --secure {secure_dir}: identity {identity!r}: cannot read "
                             f"{path} ({e.strerror})")
    return {k: os.path.abspath(v) for k, v in files.items()}


def session_config(endpoints: list[str], secure_dir: str | None = None, identity: str = "operator") -> zenoh.Config:
    """A Zenoh client config for the router(s) at ``endpoints``, multicast scouting off.

    With ``secure_dir`` (a keystore of ``clarkeflow secure init``) the client links over mutual
    TLS with the certificate of ``identity``; ``tcp/`` endpoints become ``tls/``.
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    if secure_dir:
        endpoints = ["tls/" + e[4:] if e.startswith("tcp/") else e for e in endpoints]
        for key, path in tls_files(secure_dir, identity).items():
            conf.insert_json5(f"transport/link/tls/{key}", json.dumps(path))
        conf.insert_json5("transport/link/tls/enable_mtls", "true")
    conf.insert_json5("connect/endpoints", json.dumps(list(endpoints)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


class Injector:
    """Streams robot A's circle to one or more segments; see the module docstring."""

    def __init__(self, session: zenoh.Session, robot: str, segments: list[int]) -> None:
        self.session = session
        self.segments = segments
        root = f"clarke/{robot}/seg"
        self.joints_pubs = [session.declare_publisher(f"{root}/{k}/joints/external", express=True)
                            for k in segments]
        self.source_pubs = [session.declare_publisher(f"{root}/{k}/source") for k in segments]
        self.stop = threading.Event()
        self.sent = 0

    def log(self, text: str) -> None:
        print(f"[inject] {text}", file=sys.stderr, flush=True)

    def wait_for_listeners(self, timeout_s: float) -> bool:
        """Wait until every segment's external encoder and controller subscribe (or the timeout)."""
        deadline = time.monotonic() + timeout_s
        pubs = self.joints_pubs + self.source_pubs
        while time.monotonic() < deadline and not self.stop.is_set():
            if all(p.matching_status.matching for p in pubs):
                return True
            self.stop.wait(0.05)
        missing = [str(p.key_expr) for p in pubs if not p.matching_status.matching]
        if missing:
            self.log(f"no subscriber yet on {missing}; streaming anyway")
        return not missing

    def switch(self, source: str) -> None:
        for p in self.source_pubs:
            p.put(source_message(source))
        self.log(f"segment(s) {self.segments}: source -> {source}")

    def stream(self, seconds: float, phi: float, period: float, rate_hz: float, theta0: float = 0.0,
               send_q_dot: bool = False, switch: bool = True) -> int:
        """Stream the circle for ``seconds`` of wall time; returns the number of samples sent."""
        step = 1.0 / rate_hz
        theta_dot = 2.0 * math.pi / period
        t0 = time.monotonic()
        switches = [LEAD_IN_S + i * 0.1 for i in range(SWITCH_REPEATS)] if switch else []
        seq = 0
        try:
            while not self.stop.is_set():
                t = time.monotonic() - t0
                if t >= seconds:
                    break
                if switches and t >= switches[0]:
                    switches.pop(0)
                    self.switch("external")
                q, q_dot = robot_a_joints(phi, theta0 + theta_dot * t, theta_dot)
                payload = joints_message(seq, t, q, q_dot if send_q_dot else None)
                for p in self.joints_pubs:
                    p.put(payload)
                seq += 1
                self.stop.wait(max(0.0, t0 + seq * step - time.monotonic()))
        finally:
            if switch:
                self.switch("trajectory")
                time.sleep(0.1)  # let the last put leave before the session closes
        self.sent = seq
        return seq


def _config_defaults(path: str | None) -> tuple[str | None, list[str]]:
    """``[robot] name`` and ``[zenoh] connect`` of a clarkeflow config (stdlib tomllib), if given."""
    if not path:
        return None, []
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise SystemExit(f"clarkeflow inject: cannot read --config {path}: {e}")
    return raw.get("robot", {}).get("name"), list(raw.get("zenoh", {}).get("connect", []))


def parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0],
                                epilog="Example: clarkeflow inject --segment 0 --seconds 20 --phi 0.6 --period 6")
    p.add_argument("--segment", type=int, action="append", metavar="K",
                   help="segment to drive (repeatable; default 0)")
    p.add_argument("--seconds", type=float, default=10.0, help="how long to stream, s (default 10)")
    p.add_argument("--phi", type=float, default=0.5, help="bending angle of the circle, rad (default 0.5)")
    p.add_argument("--period", type=float, default=8.0, help="one turn of the bending plane, s (default 8)")
    p.add_argument("--theta0", type=float, default=0.0, help="bending plane at the start, rad (default 0)")
    p.add_argument("--rate", type=float, default=100.0, help="samples per second, Hz (default 100)")
    p.add_argument("--q-dot", action="store_true", help="also send the joint rates q_dot")
    p.add_argument("--no-switch", action="store_true", help="do not touch the segments' source key")
    p.add_argument("--wait-s", type=float, default=10.0,
                   help="wait up to this long for the encoder and controller to subscribe, s (default 10)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"Zenoh router endpoint (repeatable; default from --config, else {DEFAULT_ENDPOINT})")
    p.add_argument("--robot", help=f"robot name, the <robot> of every key (default from --config, else {DEFAULT_ROBOT})")
    p.add_argument("--config", help="a clarkeflow config; only [robot] name and [zenoh] connect are read")
    p.add_argument("--secure", metavar="DIR",
                   help="secure mode: mutual TLS with a certificate of the keystore DIR (tcp/ endpoints become tls/)")
    p.add_argument("--identity", default="operator", metavar="NAME",
                   help="secure mode: the certificate to use (default operator)")
    return p


def main(argv: list[str], prog: str = "clarkeflow inject") -> int:
    args = parser(prog).parse_args(argv)
    for name in ("seconds", "period", "rate"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise SystemExit(f"{prog}: --{name} = {value!r}; bound: a finite number > 0")
    cfg_robot, cfg_connect = _config_defaults(args.config)
    robot = args.robot or cfg_robot or DEFAULT_ROBOT
    endpoints = args.connect or cfg_connect or [DEFAULT_ENDPOINT]
    segments = args.segment or [0]
    try:
        session = zenoh.open(session_config(endpoints, args.secure, args.identity))
    except zenoh.ZError as e:
        raise SystemExit(f"{prog}: cannot connect to {endpoints}: {e}")
    with session:
        inj = Injector(session, robot, segments)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: inj.stop.set())
        inj.log(f"robot A (psi = {list(ROBOT_A_PSI_DEG)} deg, d = {ROBOT_A_D_M * 1e3:g} mm) -> "
                f"robot {robot!r} segment(s) {segments}: circle phi = {args.phi:g} rad, period {args.period:g} s, "
                f"{args.rate:g} Hz for {args.seconds:g} s")
        inj.wait_for_listeners(args.wait_s)
        n = inj.stream(args.seconds, args.phi, args.period, args.rate, args.theta0, args.q_dot, not args.no_switch)
        inj.log(f"sent {n} samples")
    return 0


# --- README snippet: begin --------------------------------------------------------------------
# The body of this function is the README's "Driving the robot from another framework" client.
def readme_client(endpoint="tcp/127.0.0.1:7447", robot="demo", segment=0, seconds=10.0):
    import math, time, msgpack, zenoh
    psi, d = [math.radians(a) for a in (90.0, -30.0, 210.0)], 0.008   # robot A: 3 tendons, 8 mm
    conf = zenoh.Config.from_json5('{mode: "client", scouting: {multicast: {enabled: false}}, '
                                   f'connect: {{endpoints: ["{endpoint}"]}}}}')
    key = f"clarke/{robot}/seg/{segment}"
    with zenoh.open(conf) as session:
        t0 = time.monotonic()
        for seq in range(int(seconds * 100)):                           # 100 Hz on wall time
            t = time.monotonic() - t0
            if seq % 50 == 0:                                           # (re)select our stream
                session.put(f"{key}/source", msgpack.packb({"v": 1, "source": "external"}))
            theta, phi = 2 * math.pi * t / 8.0, 0.5                       # circle of bending planes
            q = [d * phi * math.cos(theta - p) for p in psi]             # rho_i = d phi cos(theta - psi_i)
            session.put(f"{key}/joints/external", msgpack.packb(
                {"v": 1, "seq": seq, "t": t, "q": q, "layout": {"psi": psi, "d": [d] * 3}}))
            time.sleep(max(0.0, t0 + (seq + 1) / 100 - time.monotonic()))
        session.put(f"{key}/source", msgpack.packb({"v": 1, "source": "trajectory"}))
# --- README snippet: end ----------------------------------------------------------------------
