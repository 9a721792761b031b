"""``clarkeflow logger``: records every stream of the robot into a Rerun recording and draws the robot.

Subscribes to ``clarke/<robot>/**`` and the ``@status``/``@errors`` spaces (``**`` does not match
``@`` chunks), decodes every message (a bad one is rejected on ``@errors`` like in every service),
buffers rows per entity (:mod:`services.logger.rows`) and sends them with ``send_columns`` every
``--flush-s`` (0.1 s with a viewer attached; 10 s when only writing a file: fewer, fuller chunks
make a smaller file, and the footer's per-chunk index, which the file sink keeps in memory, grows
20x slower than with 0.5 s; low-rate entities every 1 s), on the ``tick`` (sequence) and ``sim_time``
(duration) timelines taken from the messages, never from the logger's clock. The robot is drawn
in 3D on every ``--robot-every``-th tick (:mod:`services.logger.geometry`); the viewer layout is
built in code (:mod:`services.logger.blueprint`); :mod:`services.logger.read` reads a recording back.

Sinks (any combination; none given, or only an unreachable viewer = ``--rrd out/run.rrd``):

- ``--rrd PATH``: an ``.rrd`` file, written as it goes and closed with a footer on SIGINT/SIGTERM
  (``rerun rrd verify`` passes). What reached the logger since the last file flush is in a journal
  (:mod:`services.logger.parts`), so a killed logger loses nothing it received: restarted by
  ``clarkeflow up``, it finalises the killed logger's file, replays the journal and writes on into
  the next numbered part under the same recording id. ``--rrd-max-mb`` / ``--rrd-rotate-s`` start
  a new part by size or age (file-only recordings).
- ``--serve-web``: hosts a gRPC server and the web viewer on 127.0.0.1 (``--bind`` to change);
  prints the URL to open.
- ``--connect-viewer [URL]``: streams to a running viewer (``rerun``); skipped with a warning if
  nothing listens there, so a missing viewer never blocks or delays exit.

``--messages PATH`` also keeps every sample it receives, raw, with its publisher and arrival time
(:mod:`services.logger.message_log`): ``clarkeflow demo`` builds its summary from that file instead
of subscribing to every stream a second time.

Recording id: ``--recording-id``, else ``$CLARKEFLOW_RUN_ID``, else robot + time + pid.
"""

from __future__ import annotations

import os
import socket
import sys
import time
import urllib.parse
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.components as rrc
import zenoh

from common.runtime.node import Node
from common.runtime.scheduling import Scheduling
from common.runtime.session import OBSERVER_TRANSPORT
from common.wire import messages as msg
from common.wire.keys import key_kind, message_type
from common.wire.config import Config
from common.wire.messages import State
from common.runtime.cli import load, service_parser
from services.logger.blueprint import blueprint, service_style, static_entities
from services.logger.geometry import RobotShape, robot_geometry
from services.logger.message_log import MessageLog
from services.logger.parts import RESTART_ENV, Journal, Recovered, clean, journal_path, part_path, recover
from services.logger.rows import DERIVED_EVERY, Columns, LogModel
from services.logger.sinks import BlueprintSinks

APPLICATION_ID = "clarkeflow"
DEFAULT_RRD = "out/run.rrd"
DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"
FLUSH_S = 0.1
"""Send buffered columns this often (s) when a viewer is attached (--serve-web, --connect-viewer)."""
FLUSH_FILE_S = 10.0
"""... and this often when only writing a file. Every flush writes one chunk per entity (~70), and
each chunk costs schema bytes in the file and an index entry that the file sink keeps in memory
until the footer is written: flushing every 10 s instead of every 0.5 s writes 20x fewer chunks
(measured: README "Viewing a run in Rerun"). The journal covers the rows not yet flushed."""
SLOW_FLUSH_S = 1.0
"""Low-rate entities (status, missed deadlines, errors, plan, goals) are sent this often; the sinks
are flushed (and the journal emptied) after each such send."""
CHANNEL = 1 << 17
"""Samples each subscription's FIFO channel holds: the logger must not drop a burst (lockstep runs
~6x real time, ~13 k messages/s for 4 segments)."""
IDLE_S = 0.02
"""Sleep between polls of the channels when they are empty: the FIFO channels buffer meanwhile, so
one poll takes ~40 samples at 100 Hz x 4 segments (fewer wake-ups); a SIGKILL loses at most what
arrived during one such sleep (not yet in the journal)."""
REPORT_S = 1.0
"""The logger's own counters (messages, rows, CPU) go on its Status this often."""
ROBOT_EVERY = 10
"""Default ``--robot-every``: the 3D robot at 10 Hz (dt 10 ms); drawn at every tick it is ~60 % of the
bytes, at 20 Hz still ~25 %."""
RRD_MAX_MB = 100.0
"""Default ``--rrd-max-mb``: a part this large is closed and the next one started."""
STOP_DEADLINE_S = 4.0
"""After SIGINT/SIGTERM the logger exits (status 0) by this time at the latest, whatever its stop is
doing: room for the final flush and the file's footer on a loaded machine, within ``clarkeflow up``'s
5-s grace. A stop cut short leaves the journal beside the file, which a restarted logger replays, s."""
KEY_CACHE = 4096
"""Keys whose message type is remembered (bounded: garbage keys must not grow memory)."""


# ---------------------------------------------------------------------------------- writer

def _flat(values: np.ndarray, dtype, arrow_type) -> pa.Array:
    return pa.array(np.ascontiguousarray(values, dtype=dtype).reshape(-1), type=arrow_type)


def _fixed(values: np.ndarray, batch) -> pa.Array:
    """(N, w) floats as the fixed-size-list arrow array of a Rerun component batch class."""
    t = batch._ARROW_DATATYPE
    return pa.FixedSizeListArray.from_arrays(_flat(values, np.float32, pa.float32()), type=t)


def _strips(points: np.ndarray) -> pa.Array:
    """(M, P, 3) points as M LineStrip3D values (one arrow array, no per-strip Python loop)."""
    M, P, _ = points.shape
    t = rrc.LineStrip3DBatch._ARROW_DATATYPE
    inner = pa.FixedSizeListArray.from_arrays(_flat(points, np.float32, pa.float32()), type=t.value_type)
    return pa.ListArray.from_arrays(pa.array(np.arange(0, M * P + 1, P, dtype=np.int32)), inner, type=t)


def _column(descriptor, batch_cls, array: pa.Array, lengths) -> rr.ComponentColumn:
    """A component column from a prebuilt arrow array, partitioned into rows of ``lengths`` instances.

    Rerun's archetype ``columns()`` converters cost ~0.1-2 ms per call in Python; building the arrow
    arrays with numpy and passing them through costs ~20 us (the batch classes accept arrow arrays
    of their exact type as they are).
    """
    return rr.ComponentColumn(descriptor, batch_cls(array), lengths=np.asarray(lengths, dtype=np.int64))


_SCALARS = rr.Scalars.descriptor_scalars()
_STRIPS = rr.LineStrips3D.descriptor_strips()
_CENTERS = rr.Cylinders3D.descriptor_centers()
_QUATS = rr.Cylinders3D.descriptor_quaternions()
_TRANSLATION = rr.Transform3D.descriptor_translation()
_MAT3 = rr.Transform3D.descriptor_mat3x3()


class RerunWriter:
    """Sends :class:`~services.logger.rows.Columns` batches to one explicit ``RecordingStream``."""

    def __init__(self, rec: rr.RecordingStream, config: Config, root: str, shape: RobotShape | None = None) -> None:
        self.rec, self.config, self.root = rec, config, root
        self.shape = shape or RobotShape.from_config(config)
        self._styled: set[str] = set()
        self._indexes: dict[bytes, list] = {}
        self.floors: dict[str, int] = {}
        """entity -> newest tick a killed predecessor wrote: rows at or before it are not written again."""
        self.rows = 0
        self.calls = 0

    def write_static(self) -> None:
        """The static entities (and, once more, the styles of services seen so far): every part of a
        recording carries them."""
        self._styled.clear()
        for entity, archetype in static_entities(self.config, self.root, self.shape):
            self.rec.log(entity, archetype, static=True)
            self._styled.add(entity)

    def write(self, batch: list[Columns]) -> None:
        self._indexes = {}  # entities of one batch mostly share their ticks: build each index once
        for c in batch:
            floor = self.floors.get(c.entity)
            if floor is not None and len(c):
                if c.ticks[-1] > floor:  # rows come in tick order: past the predecessor's rows for good
                    del self.floors[c.entity]
                c = c.after(floor)
            if len(c) == 0:
                continue
            getattr(self, f"_{c.kind}")(c)
            self.rows += len(c)

    def _index(self, c: Columns) -> list:
        key = c.ticks.tobytes() + c.times.tobytes()
        idx = self._indexes.get(key)
        if idx is None:
            idx = self._indexes[key] = [rr.TimeColumn("tick", sequence=c.ticks),
                                        rr.TimeColumn("sim_time", duration=c.times)]
        return idx

    def _send(self, entity: str, c: Columns, columns) -> None:
        self.rec.send_columns(entity, indexes=self._index(c), columns=columns)
        self.calls += 1

    def _path(self, c: Columns) -> str:
        return f"{self.root}/{c.entity}"

    def _scalars(self, c: Columns) -> None:
        path = self._path(c)
        if path not in self._styled:  # services appear at run time: style them on first sight
            self._styled.add(path)
            head, _, name = c.entity.partition("/")
            if head in ("status", "missed"):
                what = "rate (Hz)" if head == "status" else "missed deadlines"
                self.rec.log(path, service_style(name, what), static=True)
        values = c.data["scalars"]
        if isinstance(values, list):  # rows of different widths
            flat, lengths = np.concatenate(values), [len(v) for v in values]
        else:
            flat, lengths = values, [values.shape[1]] * values.shape[0]
        self._send(path, c, [_column(_SCALARS, rrc.ScalarBatch, _flat(flat, np.float64, pa.float64()), lengths)])

    def _text(self, c: Columns) -> None:
        self._send(self._path(c), c, rr.TextLog.columns(text=c.data["text"], level=c.data["level"]))

    def _state(self, c: Columns) -> None:
        self._send(self._path(c), c, rr.StateChange.columns(state=c.data["state"]))

    def _robot(self, c: Columns) -> None:
        sh = self.shape
        g = robot_geometry(c.data["rho"], sh)
        B, K, P = len(c), sh.K, sh.points
        base = self._path(c)
        self._send(f"{base}/backbone", c,
                   [_column(_STRIPS, rrc.LineStrip3DBatch, _strips(g.backbone.reshape(B * K, P, 3)), [K] * B)])
        if not c.entity.endswith("/measured"):
            return
        D = sh.disks
        self._send(f"{base}/disks", c, [
            _column(_CENTERS, rrc.Translation3DBatch, _fixed(g.disk_centers.reshape(-1, 3), rrc.Translation3DBatch),
                    [K * D] * B),
            _column(_QUATS, rrc.RotationQuatBatch, _fixed(g.disk_quaternions.reshape(-1, 4), rrc.RotationQuatBatch),
                    [K * D] * B)])
        tendons = g.tendon_strips()
        N = tendons.shape[1]
        self._send(f"{base}/tendons", c,
                   [_column(_STRIPS, rrc.LineStrip3DBatch, _strips(tendons.reshape(B * N, D + 1, 3)), [N] * B)])
        for k in range(K):
            mats = np.swapaxes(g.tips[:, k, :3, :3], 1, 2)  # Rerun stores 3x3 matrices column-major
            self._send(f"{base}/tip/{k}", c, [
                _column(_TRANSLATION, rrc.Translation3DBatch, _fixed(g.tips[:, k, :3, 3], rrc.Translation3DBatch),
                        [1] * B),
                _column(_MAT3, rrc.TransformMat3x3Batch, _fixed(mats.reshape(B, 9), rrc.TransformMat3x3Batch),
                        [1] * B)])


# ---------------------------------------------------------------------------------- sinks

def _reachable(url: str, timeout: float = 0.5) -> bool:
    """Whether something accepts TCP connections at a ``rerun+http://host:port/proxy`` URL."""
    u = urllib.parse.urlparse(url.replace("rerun+", "", 1).replace("rerun://", "http://", 1))
    try:
        with socket.create_connection((u.hostname or "127.0.0.1", u.port or 9876), timeout=timeout):
            return True
    except OSError:
        return False


def web_viewer_url(web_port: int, grpc_url: str, host: str = "127.0.0.1") -> str:
    return f"http://{host}:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"


def file_sink_path(args, viewer_up: bool) -> Path | None:
    """The ``.rrd`` path the flags ask for (see the module docstring), or None for viewer-only sinks;
    ``viewer_up``: something listens at ``--connect-viewer``."""
    if args.rrd:
        return Path(args.rrd)
    if not args.serve_web and not viewer_up:
        return Path(DEFAULT_RRD)  # no sink given, or only a viewer nobody runs: keep the data in a file
    return None


class RrdFiles:
    """The file sink of a recording: the part being written, rotation, the journal (:mod:`services.logger.parts`).

    Parameters
    ----------
    base : path of part 0 (``--rrd``).
    part : number of the part to write first (0, or the next one after a crash).
    max_bytes : start a new part once the current one is this large (0 = never).
    rotate_s : start a new part after this much wall time (0 = never).
    rotate : False when other sinks (viewers) are attached: a new part replaces every sink.
    """

    def __init__(self, base: Path, part: int = 0, max_bytes: int = 0, rotate_s: float = 0.0,
                 rotate: bool = True) -> None:
        self.base, self.part = Path(base), part
        self.max_bytes, self.rotate_s = (max_bytes, rotate_s) if rotate else (0, 0.0)
        self.opened = time.monotonic()
        self.journal = Journal(journal_path(self.base))
        self.path.parent.mkdir(parents=True, exist_ok=True)

    @property
    def path(self) -> Path:
        return part_path(self.base, self.part)

    def sink(self) -> rr.FileSink:
        return rr.FileSink(str(self.path))

    def due(self, now: float) -> bool:
        """Whether the current part is full (size or age)."""
        if self.rotate_s and now - self.opened >= self.rotate_s:
            return True
        return bool(self.max_bytes) and self.path.exists() and self.path.stat().st_size >= self.max_bytes

    def next(self, now: float) -> rr.FileSink:
        self.part += 1
        self.opened = now
        return self.sink()


def open_recording(args, config: Config, root: str, recording_id: str, files: RrdFiles | None,
                   viewer_up: bool, say=print) -> tuple[rr.RecordingStream, BlueprintSinks]:
    """A recording stream with the sinks the flags ask for (see the module docstring), and what sets
    its sinks again (a new part) with the blueprint."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id, send_properties=True)
    setter = BlueprintSinks(rec, blueprint(config, root), APPLICATION_ID)
    sinks = [files.sink()] if files else []
    server = None
    if args.serve_web:
        server = rr.GrpcServerSink(bind_ip=args.bind, port=args.grpc_port, server_memory_limit=args.memory_limit)
        sinks.append(server)
    if args.connect_viewer:
        if viewer_up:
            sinks.append(rr.GrpcSink(args.connect_viewer))
        else:
            say(f"no viewer at {args.connect_viewer}: not streaming there (start `rerun` first)")
    setter.set(*sinks)
    rec.send_recording_name(recording_name(root))
    if server is not None:
        grpc_url = f"rerun+http://{'127.0.0.1' if args.bind in ('0.0.0.0', '::') else args.bind}:{args.grpc_port}/proxy"
        rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=grpc_url)
        say(f"web viewer: {web_viewer_url(args.web_port, grpc_url)}  (native: rerun --connect {grpc_url})")
    if files:
        say(f"recording {recording_id} to {files.path}  (view it with: rerun {files.path})")
    return rec, setter


def recording_name(root: str) -> str:
    return f"clarkeflow {root}"


def close_recording(rec: rr.RecordingStream, say=print) -> None:
    """Flush and close every sink (the file gets its footer); never waits long for a viewer."""
    try:
        rec.flush(timeout_sec=2.0)
    except RuntimeError as e:
        say(f"flush: {e}")
    rec.disconnect()


# ---------------------------------------------------------------------------------- service loop

class Logger:
    """The service: subscriptions, journal, decode, buffer, periodic column writes, rotation."""

    def __init__(self, node: Node, config: Config, flush_s: float = FLUSH_S, robot_every: int = ROBOT_EVERY,
                 derived_every: int = DERIVED_EVERY, messages: MessageLog | None = None) -> None:
        self.node, self.config, self.flush_s, self.messages = node, config, flush_s, messages
        self.root = node.keys.robot
        self.model = LogModel(config, self.root, robot_every=robot_every, derived_every=derived_every)
        self.rec: rr.RecordingStream | None = None
        self.sinks: BlueprintSinks | None = None
        self.writer: RerunWriter | None = None
        self.files: RrdFiles | None = None
        self._subs: list = []
        self._polled = time.monotonic()  # when the last poll started (the message log's seen_until)
        self._types: dict[str, type | None] = {}
        self.flushes = 0
        self.rejected = 0
        self.unknown = 0
        self.parts = 1
        self.replayed = 0

    def subscribe(self) -> None:
        """Data subscriptions with Zenoh FIFO channels (filled by Zenoh without taking the GIL, drained
        in batches by the main loop: cheaper than a Python callback per sample, and a busy main loop
        does not stall Zenoh's receive threads). The latched plan and goals are also fetched as the
        Node's inputs, so a late logger still gets them (duplicates are dropped by seq). Called before
        the recording is opened, so nothing is missed while a restarted logger takes over its files."""
        keys, node = self.node.keys, self.node
        # The data keys from other sessions only: the Node's own inputs wake its loop with
        # session-local samples on their keys (plan, goals), which are not messages. The logger's
        # own Status and Errors are recorded too (``**`` does not match the ``@`` chunks).
        self._subs = [node.session.declare_subscriber(f"{keys.root}/**", zenoh.handlers.FifoChannel(CHANNEL),
                                                      allowed_origin=zenoh.Locality.REMOTE)]
        self._subs += [node.session.declare_subscriber(k, zenoh.handlers.FifoChannel(CHANNEL))
                       for k in (keys.status(), keys.errors())]
        node.subscribe(keys.plan, msg.Plan, self.fetched, latched=True)
        node.subscribe(keys.goal("*"), msg.Clarke, self.fetched, latched=True)

    def unsubscribe(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        self._subs = []

    def poll(self) -> int:
        """Journal (and with a message log, log), then handle, everything the subscriptions hold now;
        the number of samples."""
        frames, logged, log = [], [], self.messages
        start = time.monotonic()
        for sub in self._subs:
            while (sample := sub.try_recv()) is not None:
                if sample.kind == zenoh.SampleKind.PUT:
                    frame = (str(sample.key_expr), sample.payload.to_bytes())
                    frames.append(frame)
                    if log is not None:
                        logged.append([frame[0], log.source(sample), frame[1]])
        if log is not None:
            log.append(start, self._polled, logged)
        self._polled = start
        self.take_in(frames)
        return len(frames) + self.node.poll()

    def take_in(self, frames: list[tuple[str, bytes]]) -> None:
        """Raw samples (key, payload): into the journal first (a kill loses none of them), then decoded."""
        if self.files is not None:
            self.files.journal.append(frames)
        for key, payload in frames:
            self.handle(key, payload)

    def handle(self, key: str, payload: bytes) -> None:
        typ = self._types.get(key, False)
        if typ is False:
            typ = message_type(key_kind(key)[0])
            if len(self._types) < KEY_CACHE:
                self._types[key] = typ
        if typ is None:
            self.unknown += 1
            return
        try:
            m = msg.decode(typ, payload)
        except msg.MessageError as e:
            self.rejected += 1
            self.node.reject_payload(key, str(e), payload)
            return
        self.record(m, key)

    def fetched(self, m: msg.Message, key: str) -> None:
        """A message of the Node's latched inputs (plan, goals): journalled like the rest, then recorded."""
        if self.files is not None:
            self.files.journal.append([(key, msg.encode(m))])
        self.record(m, key)

    def record(self, m: msg.Message, key: str) -> None:
        """Add one valid message to the log model."""
        try:
            self.model.add(key, m)
        except Exception as e:  # no input may crash the logger: report it like a bad message
            self.rejected += 1
            self.node.reject(key, f"logger could not record it: {type(e).__name__}: {e}", m.seq)
            return
        if isinstance(m, msg.Tick):
            self.node.sim_time = m.t
            self.node.rate.mark()

    def flush(self, final: bool = False, slow: bool = True) -> None:
        self.writer.write(self.model.take(final=final, slow=slow))
        self.flushes += 1

    def sync(self, now: float) -> None:
        """After a full flush: every sink flushed (the rows are in the file), the journal emptied, and a
        full part closed (it gets its footer) for the next one."""
        try:
            self.rec.flush(timeout_sec=2.0)
        except RuntimeError as e:
            self.node.log(f"flush: {e} (the journal keeps the rows)")
            return
        files = self.files
        if files is None:
            return
        files.journal.clear()
        if files.due(now):
            done = files.path
            self.sinks.set(files.next(now))
            self.rec.send_recording_name(recording_name(self.root))
            self.writer.write_static()
            self.parts += 1
            self.node.log(f"{done} complete ({done.stat().st_size / 1e6:.1f} MB); recording on into {files.path}")

    def _report(self, cpu0: float, wall0: float) -> tuple[float, float]:
        """CPU (utime + stime of the whole process, s) and wall time since the loop started, on Status."""
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        self.node.detail.update(messages=self.model.count, duplicates=self.model.duplicates,
                                rejected=self.rejected, rows=self.writer.rows, flushes=self.flushes,
                                parts=self.parts, replayed=self.replayed, cpu_s=round(cpu, 3),
                                cpu_share=round(cpu / wall, 4) if wall > 0 else 0.0)
        return cpu, wall

    def run(self, rec: rr.RecordingStream, sinks: BlueprintSinks, files: RrdFiles | None = None,
            recovered: Recovered | None = None) -> None:
        """Record until the node stops; ``sinks`` sets the sinks of a new part; ``recovered`` is what a
        killed predecessor left (replayed first)."""
        node = self.node
        self.rec, self.sinks, self.files = rec, sinks, files
        self.writer = RerunWriter(rec, self.config, self.root)
        self.writer.write_static()
        if recovered is not None:
            self.writer.floors.update(recovered.floors)
            self.take_in(recovered.replay)
            self.replayed = len(recovered.replay)
        node.set_state(State.RUNNING)
        cpu0, wall0 = time.process_time(), time.monotonic()
        next_flush = wall0 + self.flush_s
        next_slow = wall0 + SLOW_FLUSH_S
        next_report = wall0
        while node.running:
            if not self.poll():
                node.stop_event.wait(IDLE_S)
            now = time.monotonic()
            if now >= next_flush:
                slow = now >= next_slow
                self.flush(slow=slow)
                next_flush = now + self.flush_s
                if slow:
                    next_slow = now + SLOW_FLUSH_S
                    self.sync(now)
            if now >= next_report:
                self._report(cpu0, wall0)
                next_report = now + REPORT_S
        node.default_priority()  # the final flush must not starve behind the machine's load
        self.poll()  # what arrived before the stop
        self.unsubscribe()
        self.flush(final=True)
        cpu, wall = self._report(cpu0, wall0)
        node.log(f"logged {self.model.count} messages ({self.model.duplicates} duplicates, {self.rejected} rejected) "
                 f"as {self.writer.rows} rows in {self.flushes} flushes, {self.parts} part(s); cpu {cpu:.2f} s "
                 f"over {wall:.1f} s wall ({100 * cpu / max(wall, 1e-9):.1f}% of one core)")


def default_recording_id(robot: str) -> str:
    return f"{robot}-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"


def main(argv: list[str], prog: str = "clarkeflow logger") -> int:
    p = service_parser(prog, __doc__.splitlines()[0])
    g = p.add_argument_group("rerun")
    g.add_argument("--rrd", metavar="PATH", help=f"save the recording to this .rrd file (default {DEFAULT_RRD} "
                                                 f"when no other sink is given); further parts PATH-stem.N.rrd")
    g.add_argument("--rrd-max-mb", type=float, default=RRD_MAX_MB, metavar="MB",
                   help=f"start a new numbered part once the file is this large (default {RRD_MAX_MB:g}; 0 = never)")
    g.add_argument("--rrd-rotate-s", type=float, default=0.0, metavar="S",
                   help="start a new numbered part after this many seconds (default 0 = never)")
    g.add_argument("--serve-web", action="store_true", help="host the web viewer and a gRPC server; prints the URL")
    g.add_argument("--web-port", type=int, default=9090, help="web viewer HTTP port (default 9090)")
    g.add_argument("--grpc-port", type=int, default=9876, help="gRPC server port of --serve-web (default 9876)")
    g.add_argument("--bind", default="127.0.0.1",
                   help="address the --serve-web gRPC server binds (default 127.0.0.1; the web viewer's HTTP "
                        "server itself binds every interface)")
    g.add_argument("--memory-limit", default="1GiB", help="--serve-web server memory limit (oldest data dropped)")
    g.add_argument("--connect-viewer", metavar="URL", nargs="?", const=DEFAULT_VIEWER_URL,
                   help=f"stream to a running viewer (default URL {DEFAULT_VIEWER_URL})")
    g.add_argument("--recording-id", help="Rerun recording id (default $CLARKEFLOW_RUN_ID, else the killed "
                                          "predecessor's id when restarted, else robot + time + pid); "
                                          "processes with the same id merge into one recording")
    g.add_argument("--flush-s", type=float, help=f"send buffered columns this often, s (default {FLUSH_S} with a "
                                                 f"viewer sink, {FLUSH_FILE_S} when only writing a file)")
    g.add_argument("--robot-every", type=int, default=ROBOT_EVERY, metavar="N",
                   help=f"draw the 3D robot on every N-th tick (default {ROBOT_EVERY}; 1 = every tick; "
                        f"the plots keep every tick)")
    g.add_argument("--derived-every", type=int, default=DERIVED_EVERY, metavar="N",
                   help=f"write the derived quantities (setpoint velocity, acceleration, bending, joint space, "
                        f"open-loop model) on every N-th tick (default {DERIVED_EVERY}; 1 = every tick; the "
                        f"streams themselves keep every tick)")
    g.add_argument("--strict", action="store_true", help="Rerun strict mode: bad data raises (tests)")
    p.add_argument("--messages", metavar="PATH",
                   help="also keep every sample received, raw, with its publisher and arrival time, in PATH "
                        "(msgpack; what clarkeflow demo builds its summary from)")
    args, config, settings = load(p, argv)
    for name in ("rrd_max_mb", "rrd_rotate_s"):
        if getattr(args, name) < 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0")
    for name in ("robot_every", "derived_every"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.strict:
        rr.set_strict_mode(True)

    def say(text: str) -> None:
        print(f"[logger] {text}", file=sys.stderr, flush=True)

    restarted = os.environ.get(RESTART_ENV, "0") not in ("", "0")
    viewer_up = bool(args.connect_viewer) and _reachable(args.connect_viewer)
    path = file_sink_path(args, viewer_up)
    viewers = args.serve_web or viewer_up
    with Node("logger", settings, scheduling=Scheduling.from_config(config, "observer"),
              transport=OBSERVER_TRANSPORT, stop_deadline_s=STOP_DEADLINE_S) as node:
        flush_s = args.flush_s or (FLUSH_S if viewers else FLUSH_FILE_S)
        messages = MessageLog(Path(args.messages), append=restarted) if args.messages else None
        logger = Logger(node, config, flush_s=flush_s, robot_every=args.robot_every, derived_every=args.derived_every,
                        messages=messages)
        logger.subscribe()  # before taking over the files: the channels buffer meanwhile
        recovered = None
        files = None
        if path is not None:
            if restarted:
                recovered = recover(path, say)
            else:
                clean(path)
            files = RrdFiles(path, part=recovered.next_part if recovered else 0,
                             max_bytes=int(args.rrd_max_mb * 1e6), rotate_s=args.rrd_rotate_s, rotate=not viewers)
        recording_id = (args.recording_id or os.environ.get("CLARKEFLOW_RUN_ID")
                        or (recovered.recording_id if recovered else None) or default_recording_id(settings.robot))
        rec, sinks = open_recording(args, config, settings.robot, recording_id, files, viewer_up, say)
        complete = False
        try:
            logger.run(rec, sinks, files, recovered)
            complete = True
        finally:
            close_recording(rec, say)
            if files is not None:  # a complete recording needs no journal; otherwise the next logger replays it
                files.journal.close(remove=complete)
            if messages is not None:
                messages.close()
    return 0
