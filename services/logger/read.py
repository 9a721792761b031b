"""Read a clarkeflow ``.rrd`` back into numpy (tests, notebooks): ``rerun.chunk.RrdReader`` underneath.

>>> rec = read_recording("out/demo.rrd")                          # doctest: +SKIP
>>> ticks, t, rho = rec.scalars("demo/seg/0/measured")             # doctest: +SKIP
>>> ticks, t, strips = rec.column("demo/robot/measured/backbone", "LineStrips3D:strips")  # doctest: +SKIP

Rows of an entity are merged over its chunks and sorted by ``tick``; ``t`` is the ``sim_time``
timeline in seconds. Works on files without a footer too (a logger that was killed). A recording
rotated into numbered parts (``out/run.rrd``, ``out/run.1.rrd``, ...: :mod:`services.logger.parts`)
is read as one from the path of its first part.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa


@dataclass
class Recording:
    """The chunks of a recording (every part), by entity; ``recording_ids`` are the distinct ids in part order."""

    path: str
    recording_ids: list[str]
    blueprints: int
    parts: list[str] = field(default_factory=list)
    temporal: dict[str, list[Any]] = field(default_factory=dict)   # entity -> chunks
    static: dict[str, list[Any]] = field(default_factory=dict)

    @property
    def entities(self) -> set[str]:
        """Entity paths with temporal data (without the leading ``/``)."""
        return set(self.temporal)

    def components(self, entity: str, static: bool = False) -> set[str]:
        chunks = (self.static if static else self.temporal).get(entity.strip("/"), [])
        return {n for c in chunks for n in c.to_record_batch().schema.names}

    def column(self, entity: str, component: str) -> tuple[np.ndarray, np.ndarray, list]:
        """(ticks, sim_time s, values) of one component of a temporal entity, sorted by tick."""
        ticks, times, values = [], [], []
        for c in self.temporal.get(entity.strip("/"), []):
            rb = c.to_record_batch()
            if component not in rb.schema.names:
                continue
            ticks += rb.column("tick").to_pylist()
            times += (rb.column("sim_time").cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9).tolist()
            values += rb.column(component).to_pylist()
        order = np.argsort(np.asarray(ticks, dtype=np.int64), kind="stable")
        return (np.asarray(ticks, dtype=np.int64)[order], np.asarray(times, dtype=np.float64)[order],
                [values[i] for i in order])

    def scalars(self, entity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ticks, sim_time s, values (N, w)) of a Scalars entity."""
        ticks, times, values = self.column(entity, "Scalars:scalars")
        return ticks, times, np.array(values, dtype=np.float64)

    def texts(self, entity: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """(ticks, sim_time s, text) of a TextLog entity (one entry per row)."""
        ticks, times, values = self.column(entity, "TextLog:text")
        return ticks, times, [v[0] if isinstance(v, list) else v for v in values]

    def static_value(self, entity: str, component: str) -> list:
        for c in self.static.get(entity.strip("/"), []):
            rb = c.to_record_batch()
            if component in rb.schema.names:
                return rb.column(component).to_pylist()[-1]
        raise KeyError(f"{entity}: no static {component}")

    def timelines(self, entity: str) -> set[str]:
        return {n for c in self.temporal.get(entity.strip("/"), []) for n in c.timeline_names}


def read_recording(path: str | Path, parts: bool = True) -> Recording:
    """Read the recording at ``path``; with ``parts``, also its numbered parts (``<stem>.<n>.rrd``)."""
    from rerun.chunk import RrdReader

    from services.logger.parts import existing_parts

    files = (existing_parts(Path(path)) or [Path(path)]) if parts else [Path(path)]
    rec = Recording(str(path), [], 0, [str(f) for f in files])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer" on files of a killed logger
        for f in files:
            reader = RrdReader(str(f))
            rec.recording_ids += [r.recording_id for r in reader.recordings() if r.recording_id not in rec.recording_ids]
            rec.blueprints += len(reader.blueprints())
            for c in reader.stream().to_chunks():
                target = rec.static if c.is_static else rec.temporal
                target.setdefault(c.entity_path.lstrip("/"), []).append(c)
    return rec
