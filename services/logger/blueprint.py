"""The logger's viewer layout (blueprint), series styles and static scene, built in code.

Layout: the robot in 3D on the left; on the right, tabs:

- **Closed loop** (the paper's closed-loop figure, one row per segment, joint space):
  desired vs open loop (PT1 model driven by the desired joints) | desired vs closed loop
  (measured joints) | desired joint velocity | desired joint acceleration.
- **Clarke**: per segment desired/measured/commanded ``[Re, Im]``, bending angle phi and plane
  theta (desired vs measured), tracking error.
- **Plan**: the planned Clarke trajectory of every segment (position, velocity, acceleration),
  sampled from each Plan message, and the plan log.
- **Services**: loop rate and state of every service, missed deadlines, errors and events.
- **Setup**: Table I parameters and every segment's layout.
"""

from __future__ import annotations

import colorsys
import zlib

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from common.wire.config import Config
from services.logger.geometry import RobotShape

SEGMENT_COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40),
                  (148, 103, 189), (140, 86, 75), (227, 119, 194), (23, 190, 207)]
JOINT_COLORS = [(228, 26, 28), (55, 126, 184), (77, 175, 74), (152, 78, 163), (255, 127, 0),
                (166, 86, 40), (247, 129, 191), (153, 153, 153), (0, 160, 160), (200, 180, 0)]
RE, IM = (31, 119, 180), (214, 39, 40)
DESIRED_3D = (235, 235, 235, 150)
W_DESIRED, W_MEASURED, W_THIN = 3.0, 1.4, 1.0


def seg_color(k: int) -> tuple[int, int, int]:
    return SEGMENT_COLORS[k % len(SEGMENT_COLORS)]


def joint_color(i: int) -> tuple[int, int, int]:
    return JOINT_COLORS[i % len(JOINT_COLORS)]


def light(c, f: float = 0.55) -> tuple[int, int, int]:
    """``c`` mixed with white (f = share of white)."""
    return tuple(int(round(x + (255 - x) * f)) for x in c[:3])


def dark(c, f: float = 0.35) -> tuple[int, int, int]:
    return tuple(int(round(x * (1 - f))) for x in c[:3])


def name_color(name: str) -> tuple[int, int, int]:
    """A stable, distinct colour for a service name."""
    h = (zlib.crc32(name.encode()) % 360) / 360.0
    r, g, b = colorsys.hls_to_rgb(h, 0.5, 0.65)
    return int(r * 255), int(g * 255), int(b * 255)


def _pair(label: str, width: float, re=RE, im=IM, shade=lambda c: c) -> rr.SeriesLines:
    return rr.SeriesLines(names=[f"Re {label}", f"Im {label}"], colors=[shade(re), shade(im)], widths=[width, width])


def _joints(n: int, label: str, width: float, shade=lambda c: c) -> rr.SeriesLines:
    return rr.SeriesLines(names=[f"q{i + 1} {label}" for i in range(n)],
                          colors=[shade(joint_color(i)) for i in range(n)], widths=[width] * n)


def series_styles(config: Config, root: str) -> dict[str, object]:
    """Static SeriesLines/SeriesPoints per scalar entity (names, colours, widths)."""
    out: dict[str, object] = {
        f"{root}/clock": rr.SeriesLines(names=["wall - sim time (s)"], colors=[(120, 120, 120)], widths=[W_THIN]),
    }
    for k, seg in enumerate(config.segments):
        s, n = f"{root}/seg/{k}", seg.n
        out.update({
            f"{s}/setpoint": _pair("desired", W_DESIRED, shade=light),
            f"{s}/setpoint/rho_dot": _pair("desired velocity", W_MEASURED),
            f"{s}/setpoint/rho_ddot": _pair("desired acceleration", W_MEASURED),
            f"{s}/setpoint/bending": rr.SeriesLines(names=["phi desired", "theta desired"],
                                                     colors=[light((44, 160, 44)), light((148, 103, 189))],
                                                     widths=[W_DESIRED] * 2),
            f"{s}/setpoint/joints": _joints(n, "desired", W_DESIRED, shade=light),
            f"{s}/setpoint/joints/velocity": _joints(n, "desired velocity", W_MEASURED),
            f"{s}/setpoint/joints/acceleration": _joints(n, "desired acceleration", W_MEASURED),
            f"{s}/setpoint/joints/open_loop": _joints(n, "open loop (PT1 model)", W_MEASURED, shade=dark),
            f"{s}/measured": _pair("measured", W_MEASURED, shade=dark),
            f"{s}/measured/bending": rr.SeriesLines(names=["phi measured", "theta measured"],
                                                     colors=[dark((44, 160, 44)), dark((148, 103, 189))],
                                                     widths=[W_MEASURED] * 2),
            f"{s}/command": _pair("command", W_THIN),
            f"{s}/joints/measured": _joints(n, "measured (closed loop)", W_MEASURED, shade=dark),
            f"{s}/joints/command": _joints(n, "command", W_THIN),
            f"{s}/error": rr.SeriesLines(names=["e Re", "e Im", "|e|"], colors=[RE, IM, (40, 40, 40)],
                                         widths=[W_THIN, W_THIN, W_MEASURED]),
            f"{s}/goal": rr.SeriesPoints(names=["Re goal", "Im goal"], colors=[dark(RE), dark(IM)],
                                         markers=["cross", "cross"], marker_sizes=[6.0, 6.0]),
            f"{s}/external/setpoint": _pair("external setpoint", W_THIN),
            f"{root}/plan/seg/{k}": _seg_pair(k, "planned"),
            f"{root}/plan/seg/{k}/rho_dot": _seg_pair(k, "planned velocity"),
            f"{root}/plan/seg/{k}/rho_ddot": _seg_pair(k, "planned acceleration"),
        })
    return out


def _seg_pair(k: int, label: str) -> rr.SeriesLines:
    c = seg_color(k)
    return rr.SeriesLines(names=[f"seg {k} Re {label}", f"seg {k} Im {label}"], colors=[c, light(c, 0.45)],
                          widths=[W_MEASURED, W_MEASURED])


def service_style(name: str, what: str) -> rr.SeriesLines:
    return rr.SeriesLines(names=[f"{name} {what}"], colors=[name_color(name)], widths=[W_MEASURED])


# ---------------------------------------------------------------------------------- static scene

def table_markdown(config: Config, root: str) -> str:
    """Table I of the paper (as configured) and every segment's layout, as Markdown."""
    lim, ctl, sim, pl = config.limits, config.controller, config.sim, config.planner
    rows = [
        ("phi_max", f"{pl.phi_max:.4f}", "rad", "largest bending angle sampled"),
        ("theta_max", f"{pl.theta_max:.4f}", "rad", "bending planes sampled in [-theta_max, theta_max)"),
        ("v_max", f"{lim.v_max:g}", "m/s", "joint velocity limit"),
        ("a_max", f"{lim.a_max:g}", "m/s^2", "joint acceleration limit"),
        ("k_p", f"{ctl.kp:g}", "-", "proportional gain"),
        ("tau_ff", f"{ctl.tau_ff:g}", "s", "pre-compensation time constant"),
        ("dt", f"{sim.dt:g}", "s", "sampling time"),
        ("tau", f"{sim.tau:g}", "s", "PT1 time constant of every actuator"),
        ("noise", f"{sim.noise:g}", "m", "uniform measurement noise amplitude"),
        ("trajectory", config.trajectory.mode, "-", "manifold limits"),
    ]
    lines = [f"# clarkeflow: robot `{root}`", "", f"config: `{config.path}`", "",
             "## Parameters (paper, Table I)", "", "| variable | value | unit | description |",
             "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    lines += ["", "## Segments", "", "| k | n | psi (deg) | d (mm) | d_ref (mm) | l (m) | start [Re, Im] (m) |",
              "|---|---|---|---|---|---|---|"]
    for seg, lay in zip(config.segments, config.layouts()):
        psi = ", ".join(f"{np.degrees(p):.1f}" for p in seg.psi)
        d = ", ".join(f"{x * 1e3:g}" for x in seg.d)
        lines.append(f"| {seg.index} | {seg.n} | {psi} | {d} | {lay.d_ref * 1e3:g} | {seg.l:g} | "
                     f"[{seg.start[0]:g}, {seg.start[1]:g}] |")
    return "\n".join(lines) + "\n"


def static_entities(config: Config, root: str, shape: RobotShape) -> list[tuple[str, object]]:
    """(entity, archetype) pairs logged once, static: metadata, scene, styles of the 3D robot."""
    K, D = shape.K, shape.disks
    seg_cols = [seg_color(k) for k in range(K)]
    out: list[tuple[str, object]] = [
        (f"{root}/config", rr.TextDocument(table_markdown(config, root), media_type="text/markdown")),
        (f"{root}/robot", rr.ViewCoordinates.RIGHT_HAND_Z_UP),
        (f"{root}/robot/base_plate", rr.Cylinders3D(lengths=[0.004], radii=[2.2 * shape.disk_radius],
                                                    centers=[[0.0, 0.0, -0.002]], colors=[(110, 110, 120)])),
        (f"{root}/robot/measured/backbone", rr.LineStrips3D.from_fields(
            radii=[0.0012] * K, colors=seg_cols, labels=[f"seg {k}" for k in range(K)], show_labels=False)),
        (f"{root}/robot/desired/backbone", rr.LineStrips3D.from_fields(
            radii=[0.0007] * K, colors=[DESIRED_3D] * K, labels=[f"seg {k} desired" for k in range(K)],
            show_labels=False)),
        (f"{root}/robot/measured/disks", rr.Cylinders3D.from_fields(
            lengths=[0.0012] * (K * D), radii=[shape.disk_radius] * (K * D),
            colors=[(*light(seg_cols[j // D], 0.6), 235) for j in range(K * D)])),
        (f"{root}/robot/measured/tendons", rr.LineStrips3D.from_fields(
            radii=[0.00035] * sum(shape.joints),
            colors=[dark(seg_cols[k], 0.25) for k in range(K) for _ in range(shape.joints[k])],
            labels=[f"seg {k} q{i + 1}" for k in range(K) for i in range(shape.joints[k])], show_labels=False)),
    ]
    for k in range(K):
        out.append((f"{root}/robot/measured/tip/{k}", rr.TransformAxes3D(0.012)))
    for k, (seg, lay) in enumerate(zip(config.segments, config.layouts())):
        out.append((f"{root}/seg/{k}", rr.AnyValues(n=seg.n, psi=list(seg.psi), d=list(seg.d), d_ref=lay.d_ref,
                                                     l=seg.l, start=list(seg.start))))
    out += list(series_styles(config, root).items())
    return out


# ---------------------------------------------------------------------------------- blueprint

def _ts(name: str, contents, legend: bool = False, origin: str = "/") -> rrb.TimeSeriesView:
    """A time series view whose time axis is linked to every other one (zoom one, zoom all)."""
    return rrb.TimeSeriesView(origin=origin, contents=contents, name=name,
                              plot_legend=rrb.PlotLegend(visible=legend),
                              axis_x=rrb.TimeAxis(link="LinkToGlobal"))


TABS = ("Closed loop", "Clarke", "Plan", "Services", "Setup")


def blueprint(config: Config, root: str, active_tab: str = "Closed loop") -> rrb.Blueprint:
    """The viewer layout (see the module docstring); the time cursor follows the newest data."""
    K = config.K
    r = f"/{root}"
    closed = []
    clarke = []
    for k in range(K):
        s = f"{r}/seg/{k}"
        closed.append(rrb.Horizontal(
            _ts(f"open loop, seg {k} (m)", [f"{s}/setpoint/joints", f"{s}/setpoint/joints/open_loop"]),
            _ts(f"closed loop, seg {k} (m)", [f"{s}/setpoint/joints", f"{s}/joints/measured"]),
            _ts(f"velocity, seg {k} (m/s)", [f"{s}/setpoint/joints/velocity"]),
            _ts(f"acceleration, seg {k} (m/s²)", [f"{s}/setpoint/joints/acceleration"]),
        ))
        clarke.append(rrb.Horizontal(
            _ts(f"Clarke Re, Im: seg {k} (m)",
                [f"{s}/setpoint", f"{s}/measured", f"{s}/command", f"{s}/goal"], legend=k == 0),
            _ts(f"phi, theta: seg {k} (rad)", [f"{s}/setpoint/bending", f"{s}/measured/bending"],
                legend=k == 0),
            _ts(f"tracking error: seg {k} (m)", [f"{s}/error"], legend=k == 0),
            column_shares=[2, 2, 1],
        ))
    plan = rrb.Vertical(
        _ts("planned Clarke coordinates", [f"{r}/plan/seg/{k}" for k in range(K)], legend=True),
        _ts("planned Clarke velocity", [f"{r}/plan/seg/{k}/rho_dot" for k in range(K)]),
        _ts("planned Clarke acceleration", [f"{r}/plan/seg/{k}/rho_ddot" for k in range(K)]),
        rrb.TextLogView(contents=[f"{r}/plan"], name="plans"),
        row_shares=[3, 2, 2, 1],
        name="Plan",
    )
    services = rrb.Vertical(
        _ts("loop rate (Hz)", [f"{r}/status/**"], legend=True),
        rrb.StateTimelineView(origin=f"{r}/status", name="service state"),
        _ts("missed deadlines", [f"{r}/missed/**"], legend=True),
        rrb.TextLogView(contents=[f"{r}/errors/**", f"{r}/plan", *[f"{r}/seg/{k}/source" for k in range(K)]],
                        name="errors and events"),
        name="Services",
    )
    setup = rrb.Horizontal(
        rrb.TextDocumentView(origin=f"{r}/config", name="Table I and layouts"),
        _ts("sim clock: wall - sim time (s)", [f"{r}/clock"]),
        name="Setup",
    )
    robot = rrb.Spatial3DView(
        origin=f"{r}/robot", name="robot (m): measured (colour), desired (white)",
        eye_controls=rrb.EyeControls3D(position=[0.30, -0.34, 0.24], look_target=[0.0, 0.0, 0.11],
                                       eye_up=[0.0, 0.0, 1.0]),
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            robot,
            rrb.Tabs(
                rrb.Vertical(*closed, name="Closed loop"),
                rrb.Vertical(*clarke, name="Clarke"),
                plan, services, setup,
                active_tab=TABS.index(active_tab),
            ),
            column_shares=[2, 3],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="sim_time", state="collapsed", play_state="following"),
    )
