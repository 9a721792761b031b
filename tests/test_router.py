"""``clarkeflow router``: a stop that hangs in the session's close still ends, in exit 0 at the deadline."""

from __future__ import annotations

from common.runtime.stop_deadline import STOP_DEADLINE_S
from services.tools.demo import free_port
from tests.test_node import start_and_stop

HANGING_CLOSE = """
import sys, threading, zenoh
from services import router

class HangingClose:
    # the router's session, whose close never returns (as a close waiting on a link can)
    def __init__(self, session):
        self.session, self.info = session, session.info
    def close(self):
        print("closing", flush=True)
        threading.Event().wait()

real_open = zenoh.open
router.zenoh = type("Zenoh", (), {"open": staticmethod(lambda conf: HangingClose(real_open(conf))),
                                  "ZError": zenoh.ZError})
sys.exit(router.main(["--listen", sys.argv[1]]))
"""


def test_a_router_whose_close_hangs_exits_0_at_its_stop_deadline():
    """SIGTERM ends the router's loop; its session's close hangs; the stop deadline every service has
    ends the process with exit 0 and says where each thread was (a supervisor or a test waiting for
    the router's exit is not left to kill it)."""
    code, took, rest = start_and_stop(HANGING_CLOSE, f"tcp/127.0.0.1:{free_port()}", ready="listening on",
                                      then="closing", timeout=STOP_DEADLINE_S + 7.0)
    assert code == 0 and STOP_DEADLINE_S - 0.5 <= took < STOP_DEADLINE_S + 5.0, (code, took, rest)
    assert "[router] the stop did not finish in time" in rest and "in close" in rest, rest
