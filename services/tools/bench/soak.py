"""Section ``soak``: the whole system as a user runs it for a lab session, memory and disk over time.

``clarkeflow up --moves 0`` (realtime, moves forever, every service supervised, the logger writing
its default rotation) on its own router for ``--minutes`` M. Every ``SAMPLE_S`` the section reads
``VmRSS`` from ``/proc/<pid>/status`` of every process ``up`` started (and of ``up`` itself), the
size of the recording's parts and the sim's Status. Figures, each after a warm-up of
``min(60 s, M/4)``:

- ``rss_mib``: per process ``start`` (after the warm-up), ``end``, ``max`` (MiB) and
  ``slope_mib_per_h`` (least-squares slope of RSS over wall time, MiB per hour), and
  ``slope_whole_parts_mib_per_h``: the slope of the mean RSS of every recording part that began and
  ended after the warm-up (``whole_parts`` of them; None with fewer than two). The logger's RSS rises
  within a part (Rerun's file sink keeps its chunk index until the footer) and falls at the
  rotation: part means do not see that sawtooth, whereas the plain slope of a 30-minute run depends
  on where in a part it ends;
- ``recording``: ``bytes_per_min`` (slope of the parts' total size), ``mb_per_h``, ``parts``,
  ``bytes`` at the end;
- ``missed_per_min``: the sim's missed deadlines (segment-ticks) per minute after the warm-up;
  ``restarts``: processes ``up`` started more than once (crashes during the soak).

On a shared 2-core machine the missed deadlines depend on the load (the machine section records
it); the RSS and bytes slopes do not.
"""

from __future__ import annotations

import re
import tempfile
import time
from pathlib import Path

from services.tools.bench.system import System

FULL_MIN = 60.0
QUICK_MIN = 0.25
SAMPLE_S = 5.0
QUICK_SAMPLE_S = 1.0
WARMUP_MAX_S = 60.0


def rss_mib(pid: int) -> float | None:
    """Resident set size of ``pid`` (MiB), None if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def children(ppid: int) -> dict[str, int]:
    """The processes whose parent is ``ppid``, named ``service[/k]`` from their command line."""
    out: dict[str, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            if int(stat[stat.rindex(")") + 2:].split()[1]) != ppid:
                continue
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError):
            continue
        args = [a.decode(errors="replace") for a in argv if a]
        if "services.cli" not in args:
            continue
        service = args[args.index("services.cli") + 1]
        name = f"{service}/{args[args.index('--segment') + 1]}" if "--segment" in args else service
        out[name] = int(d.name)
    return out


def slope_per_s(ts: list[float], ys: list[float]) -> float | None:
    """Least-squares slope of ys over ts (per second)."""
    if len(ts) < 2:
        return None
    mt, my = sum(ts) / len(ts), sum(ys) / len(ys)
    stt = sum((t - mt) ** 2 for t in ts)
    return sum((t - mt) * (y - my) for t, y in zip(ts, ys)) / stt if stt else None


def recording_bytes(base: Path) -> tuple[int, int]:
    """(total bytes, parts) of the recording whose first part is ``base``."""
    from services.logger.parts import existing_parts

    parts = existing_parts(base)
    return sum(p.stat().st_size for p in parts if p.exists()), len(parts)


class SimStatus:
    """The sim's newest Status (missed deadlines), from a client session on the soak's router."""

    def __init__(self, endpoint: str) -> None:
        import zenoh

        from common.runtime.session import zenoh_config
        from common.wire.config import BusSettings
        from common.wire.keys import Keys

        self.session = zenoh.open(zenoh_config(BusSettings(mode="client", connect=(endpoint,))))
        self.sub = self.session.declare_subscriber(Keys("demo").status("sim"), zenoh.handlers.RingChannel(4))
        self.missed: int | None = None

    def poll(self) -> int | None:
        from common.wire import messages as msg

        while (sample := self.sub.try_recv()) is not None:
            try:
                self.missed = msg.decode(msg.Status, sample.payload.to_bytes()).missed
            except msg.MessageError:
                pass
        return self.missed

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def launch_copy(out_dir: Path, rrd: Path) -> Path:
    """deploy/launch.toml with the logger writing ``rrd`` (its default rotation otherwise)."""
    from services.tools.launcher import default_launch_path

    text = default_launch_path().read_text()
    text = re.sub(r'(\[\[service\]\]\s*\nname = "logger"\s*\n)', rf'\1args = ["--rrd", "{rrd}"]\n', text)
    path = out_dir / "soak-launch.toml"
    path.write_text(text)
    return path


def run(quick: bool = False, minutes: float | None = None, log_dir: Path | None = None,
        say=lambda text: None) -> dict:
    """The ``soak`` section (see the module docstring)."""
    minutes = (QUICK_MIN if quick else FULL_MIN) if minutes is None else minutes
    seconds = minutes * 60.0
    sample_s = QUICK_SAMPLE_S if quick or seconds < 120 else SAMPLE_S
    warmup = min(WARMUP_MAX_S, seconds / 4)
    with tempfile.TemporaryDirectory(prefix="bench-soak-") as tmp:
        base = Path(log_dir) if log_dir else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        rrd = base / "soak.rrd"
        launch = launch_copy(base, rrd)
        with System(base) as system:
            up = system.start_module("up", "services.cli", "up", "--config", str(system.config), "--launch",
                                     str(launch), "--connect", system.endpoint, "--moves", "0")
            status = SimStatus(system.endpoint)
            try:
                t0 = time.monotonic()
                samples: list[dict] = []
                next_say = t0
                while time.monotonic() - t0 < seconds:
                    system.check_running()
                    procs = {"up": up.pid, **children(up.pid)}
                    size, parts = recording_bytes(rrd)
                    samples.append({"t": time.monotonic() - t0, "rss": {n: rss_mib(p) for n, p in procs.items()},
                                    "pids": procs, "bytes": size, "parts": parts, "missed": status.poll()})
                    if time.monotonic() >= next_say:
                        say(f"[bench] soak {samples[-1]['t'] / 60:.1f}/{minutes:g} min: {len(procs)} processes, "
                            f"recording {size / 1e6:.1f} MB in {parts} part(s)")
                        next_say += 60.0
                    time.sleep(max(0.0, t0 + len(samples) * sample_s - time.monotonic()))
            finally:
                status.close()
            codes = system.stop_all()
        size, parts = recording_bytes(rrd)
    return figures(samples, warmup, minutes, up_exit=codes.get("up"), final_bytes=size, final_parts=parts)


def whole_parts(samples: list[dict]) -> list[list[dict]]:
    """The samples of every recording part that began and ended within ``samples``, part by part."""
    groups: list[list[dict]] = []
    for s in samples:
        if groups and groups[-1][0]["parts"] == s["parts"]:
            groups[-1].append(s)
        else:
            groups.append([s])
    return groups[1:-1]


def _slope_mib_per_h(pts: list[tuple[float, float]]) -> float | None:
    slope = slope_per_s([t for t, _ in pts], [v for _, v in pts]) if pts else None
    return None if slope is None else round(slope * 3600.0, 1)


def _part_means(parts: list[list[dict]], name: str) -> list[tuple[float, float]]:
    """(mean time, mean RSS of ``name``) of every part in which ``name`` was sampled throughout."""
    out = []
    for part in parts:
        vals = [s["rss"].get(name) for s in part]
        if vals and None not in vals:
            out.append((sum(s["t"] for s in part) / len(part), sum(vals) / len(vals)))
    return out


def figures(samples: list[dict], warmup: float, minutes: float, up_exit: int | None = None,
            final_bytes: int | None = None, final_parts: int | None = None) -> dict:
    """The section's figures from the samples (see the module docstring)."""
    steady = [s for s in samples if s["t"] >= warmup] or samples[-1:]
    parts = whole_parts(steady)
    rss: dict[str, dict] = {}
    for name in sorted({n for s in steady for n in s["rss"]}):
        pts = [(s["t"], s["rss"][name]) for s in steady if s["rss"].get(name) is not None]
        if not pts:
            continue
        means = _part_means(parts, name)
        rss[name] = {"start": round(pts[0][1], 1), "end": round(pts[-1][1], 1), "max": round(max(v for _, v in pts), 1),
                     "slope_mib_per_h": _slope_mib_per_h(pts),
                     "slope_whole_parts_mib_per_h": _slope_mib_per_h(means) if len(means) >= 2 else None}
    bps = slope_per_s([s["t"] for s in steady], [float(s["bytes"]) for s in steady])
    missed = [(s["t"], s["missed"]) for s in steady if s["missed"] is not None]
    span = (missed[-1][0] - missed[0][0]) / 60.0 if len(missed) >= 2 else 0.0
    pids: dict[str, set[int]] = {}
    for s in samples:
        for name, pid in s["pids"].items():
            pids.setdefault(name, set()).add(pid)
    return {
        "minutes": minutes, "warmup_s": round(warmup, 1), "samples": len(samples),
        "whole_parts": len(parts),
        "rss_mib": rss,
        "rss_slope_max_mib_per_h": max((r["slope_mib_per_h"] for r in rss.values()
                                        if r["slope_mib_per_h"] is not None), default=None),
        "recording": {"bytes_per_min": None if bps is None else round(bps * 60.0),
                      "mb_per_h": None if bps is None else round(bps * 3600.0 / 1e6, 1),
                      "bytes": final_bytes if final_bytes is not None else (samples[-1]["bytes"] if samples else 0),
                      "parts": final_parts if final_parts is not None else (samples[-1]["parts"] if samples else 0)},
        "missed_per_min": round((missed[-1][1] - missed[0][1]) / span, 2) if span > 0 else None,
        "restarts": {name: len(p) - 1 for name, p in pids.items() if len(p) > 1},
        "up_exit": up_exit,
    }
