"""What ``webviewer.py`` reads out of the page, without a browser: the hand-written protobuf coding of
the viewer's answers, the blueprint's tabs in both reference forms, the accessibility tree, the time text."""

from __future__ import annotations

import pytest

from tests.browser import webviewer as wv


def varint_field(number: int, value: int) -> bytes:
    return wv._varint(number << 3) + wv._varint(value)


def test_protobuf_fields_round_trip():
    msg = wv.pb_field(1, b"abc") + varint_field(2, 300) + wv.pb_field(1, b"") + varint_field(3, (1 << 64) - 5)
    assert wv.pb_decode(msg) == {1: [b"abc", b""], 2: [300], 3: [(1 << 64) - 5]}
    assert wv._int64((1 << 64) - 5) == -5
    assert wv.pb_field(3) == b"\x1a\x00"  # ViewerControlRequest{get_state: {}}
    with pytest.raises(ValueError, match="wire type 3"):
        wv.pb_decode(bytes([1 << 3 | 3]))


def timeline(name: str, time_type: int, end: int | None) -> bytes:
    body = wv.pb_field(1, wv.pb_field(1, name.encode())) + varint_field(2, time_type)
    if end is not None:  # TimeRange{start: 0 (omitted, proto3 default), end}
        body += wv.pb_field(3, varint_field(2, end))
    return body


def test_viewer_state_is_decoded():
    recording = (wv.pb_field(1, b"Recording:clarkeflow:run-1")
                 + wv.pb_field(2, timeline("tick", 1, 547)) + wv.pb_field(2, timeline("sim_time", 2, 5_470_000_000))
                 + wv.pb_field(3, wv.pb_field(1, wv.pb_field(1, b"sim_time")) + varint_field(2, 2)
                               + wv.pb_field(3, varint_field(1, 5_470_000_000))))
    view = wv.pb_field(1, b"id-3d") + wv.pb_field(2, b"3D") + wv.pb_field(3, b"robot")
    loading = wv.pb_field(1, b"http://x/r.rrd") + wv.pb_field(2, b"Waiting for data")
    state = wv.parse_state(wv.pb_field(2, b"Recording:clarkeflow:run-1") + wv.pb_field(3, recording)
                           + wv.pb_field(5, view) + wv.pb_field(7, loading))
    (rec,) = state.recordings
    assert rec.store_id == state.active_recording == "Recording:clarkeflow:run-1"
    assert rec.timelines["tick"] == wv.Timeline("tick", "sequence", 0, 547)
    assert rec.timelines["sim_time"] == wv.Timeline("sim_time", "duration", 0, 5_470_000_000)
    assert (rec.cursor_timeline, rec.cursor) == ("sim_time", 5_470_000_000)
    assert state.views == [wv.View("id-3d", "3D", "robot")]
    assert state.loading == ["Waiting for data"]
    assert "tick 0..547" in str(state)


class FakePage(wv.ViewerPage):
    def __init__(self, blueprint: dict) -> None:  # no browser: only the blueprint readers
        self._bp = blueprint

    def blueprint(self) -> dict:
        return self._bp


@pytest.mark.parametrize("slash", ["", "/"])
def test_tabs_and_their_views_in_both_reference_forms(slash):
    c = lambda name, kind, contents, **kw: {"ContainerBlueprint": {  # noqa: E731
        "container_kind": kind, "contents": [slash + x for x in contents], **kw}}
    bp = {
        "/container/root": c("", "Horizontal", ["view/robot", "container/tabs"]),
        "/container/tabs": c("", "Tabs", ["container/a", "container/b"], active_tab=slash + "container/b"),
        "/container/a": c("A", "Vertical", ["container/row"], display_name="A"),
        "/container/row": c("", "Horizontal", ["view/v1", "view/v2"]),
        "/container/b": c("B", "Vertical", ["view/v3"], display_name="B"),
        **{f"/view/{v}": {"ViewBlueprint": {"display_name": v.upper()}} for v in ("robot", "v1", "v2", "v3")},
    }
    page = FakePage(bp)
    assert page.tabs() == [("A", False), ("B", True)]
    assert sorted(page.tab_contents("A")) == ["V1", "V2"]
    assert page.tab_contents("B") == ["V3"]


def test_accessibility_tree_and_time_text():
    body = {"Tree": [2, 1.0, [[
        [1, ["textInput", 3, 0, 0, {"label": "Current time", "description": "Timestamp: 5\u2009470\u2009000\u2009000",
                                    "value": "+5.470s", "bounds": [834.0, 615.0, 1016.0, 637.0]}]],
        [2, ["button", 3, 0, 0, {"toggled": "true", "bounds": [412.0, 38.0, 516.0, 62.0], "children": [1]}]],
    ], None, 1]]}
    nodes = wv.parse_tree(body)
    assert nodes[1].label == "Current time" and nodes[1].value == "+5.470s"
    assert nodes[2].toggled == "true" and nodes[2].children == [1] and nodes[2].center() == (464.0, 50.0)
    assert wv.sim_seconds("+5.470s") == 5.47
    assert wv.sim_seconds("+0.000\u2009000\u2009000s") == 0.0
    with pytest.raises(ValueError):
        wv.sim_seconds("1m 05s")
