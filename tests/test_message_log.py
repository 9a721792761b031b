"""services.logger.message_log and MessageStore.from_log: the logger's message log, read back as a recorder would have filed it."""

from __future__ import annotations

import msgpack

from common.runtime.owners import ANONYMOUS, HOLD_S
from common.wire import messages as msg
from common.wire.keys import Keys
from services.logger.message_log import MessageLog, read_message_log
from services.tools.recorder import MessageStore

KEYS = Keys("demo")
A, B = ["0a1b2c3d4e5f", 7], ["99887766", 3]


def clarke(seq: int) -> bytes:
    return msg.encode(msg.Clarke(seq=seq, t=0.01 * seq, rho=(0.001 * seq, -0.002)))


def write(path, frames) -> None:
    log = MessageLog(path)
    for t, seen_until, samples in frames:
        log.append(t, seen_until, samples)
    log.close()


def test_samples_come_back_in_order_with_their_publisher_and_times(tmp_path):
    path = tmp_path / "m.msgpack"
    status = msg.encode(msg.Status(seq=1, service="sim", state=msg.State.RUNNING))
    write(path, [(1.0, 0.5, [[KEYS.measured(0), A, clarke(1)], [KEYS.status("sim"), B, status]]),
                 (1.02, 1.0, []),  # an empty poll writes nothing
                 (1.04, 1.02, [[KEYS.goal(2), None, b"\xc1"]])])
    assert list(read_message_log(path)) == [
        (1.0, 0.5, KEYS.measured(0), tuple(A), clarke(1)), (1.0, 0.5, KEYS.status("sim"), tuple(B), status),
        (1.04, 1.02, KEYS.goal(2), ANONYMOUS, b"\xc1")]


def test_a_frame_cut_off_by_a_kill_ends_the_log_and_a_restarted_logger_appends_after_the_last_whole_one(tmp_path):
    path = tmp_path / "m.msgpack"
    write(path, [(1.0, 0.5, [[KEYS.measured(0), A, clarke(1)]]), (1.1, 1.0, [[KEYS.measured(0), A, clarke(2)]])])
    data = path.read_bytes()
    path.write_bytes(data[:-5])  # the second frame torn
    assert [s[4] for s in read_message_log(path)] == [clarke(1)]
    log = MessageLog(path, append=True)
    log.append(2.0, 1.9, [[KEYS.measured(0), B, clarke(3)]])
    log.close()
    assert [(s[3], s[4]) for s in read_message_log(path)] == [(tuple(A), clarke(1)), (tuple(B), clarke(3))]
    path.write_bytes(msgpack.packb([1, 2]) + data)  # a frame of another shape is skipped
    assert [s[4] for s in read_message_log(path)] == [clarke(1), clarke(2)]
    MessageLog(path).close()  # a new (not restarted) logger starts the file afresh
    assert list(read_message_log(path)) == []


def test_the_store_of_a_log_applies_the_one_publisher_rule_with_the_logged_times(tmp_path):
    """B on A's key while A is live: foreign; once A was silent for the hold time (counted up to
    ``seen_until``, not to a late poll's own time), B takes the key over."""
    path, key, hold = tmp_path / "m.msgpack", KEYS.measured(1), HOLD_S
    write(path, [(10.0, 9.98, [[key, A, clarke(1)]]),
                 (10.1, 10.0, [[key, B, clarke(50)]]),                   # A live: foreign
                 (10.0 + 3 * hold, 10.1, [[key, B, clarke(51)]]),        # a stalled poll: still foreign
                 (10.0 + 3 * hold + 0.1, 10.0 + 3 * hold, [[key, B, clarke(52)], [key, A, clarke(2)]])])
    store = MessageStore.from_log(path)
    assert [m.seq for m in store.get("measured", 1)] == [1, 52]
    assert store.foreign == {"measured": 3}  # B's 50 and 51, then A's 2 once B owns the key


def test_the_store_of_a_log_equals_the_store_filled_live_from_the_same_samples(tmp_path):
    path = tmp_path / "m.msgpack"
    samples = [(0.1 * i, 0.1 * i - 0.1, KEYS.measured(i % 2), A if i % 5 else B, clarke(i)) for i in range(1, 30)]
    samples += [(3.0, 2.9, KEYS.setpoint(0), A, b"\x81\xa1x\x01"),  # a service's payload that does not decode
                (3.0, 2.9, KEYS.goal(0), None, b"junk"),
                (3.1, 3.0, KEYS.status("planner"), B,
                 msg.encode(msg.Status(seq=2, service="planner", state=msg.State.DONE)))]
    write(path, [(t, s, [[k, src, p]]) for t, s, k, src, p in samples])
    live = MessageStore()
    for t, s, k, src, p in samples:
        live.add(k, p, ANONYMOUS if src is None else tuple(src), t, s)
    logged = MessageStore.from_log(path)
    assert logged.data == live.data and logged.data[("measured", 0)]
    assert (logged.invalid, logged.invalid_foreign, logged.foreign) == (live.invalid, live.invalid_foreign, live.foreign)
    assert logged.invalid and logged.invalid_foreign and logged.foreign
    assert logged.latest_status("planner").state == msg.State.DONE and logged.count == live.count
