"""The flight log as MCAP (mcap.dev): ``LOGDIR/flight.mcap``, openable by Foxglove, written live.

Two channels, JSON messages with a JSON Schema (``encoding: jsonschema``) whose property descriptions carry
the units of :data:`deploy.log.UNITS`:

* ``/flight/tick`` (schema ``diffscale.FlightTick``): one message per control tick, the columns of
  ``flight_log.csv`` (:data:`deploy.log.COLUMNS`; text columns as strings, the rest numbers or null).
* ``/flight/event`` (schema ``diffscale.FlightEvent``): the records of ``events.jsonl``.

``log_time`` and ``publish_time`` are the record's UTC time (ns); the autopilot's clock is the
``ap_time_boot_ms`` field, the flight clock ``t_s``. Written without chunking, so each message reaches the
file at once (flushed every ``flush_every`` ticks, like the CSV's fsync); a process that dies leaves a file
without its summary section, which ``mcap recover`` or a streaming reader still reads.

``python -m deploy.export_mcap LOGDIR`` writes the same file from an older log's CSV and events.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

TICK_TOPIC, EVENT_TOPIC = "/flight/tick", "/flight/event"
TICK_SCHEMA, EVENT_SCHEMA = "diffscale.FlightTick", "diffscale.FlightEvent"


def tick_schema() -> dict:
    from deploy.log import COLUMNS, TEXT_COLUMNS, UNITS
    props = {c: {"type": ["string"] if c in TEXT_COLUMNS else ["number", "null"], "description": UNITS.get(c, "")}
             for c in COLUMNS}
    return {"title": TICK_SCHEMA, "type": "object", "properties": props}


def event_schema() -> dict:
    return {"title": EVENT_SCHEMA, "type": "object", "properties": {
        "t_s": {"type": "number", "description": "s, flight clock"},
        "name": {"type": "string", "description": "event name"},
        "detail": {"type": "string", "description": "what happened"},
        "utc_s": {"type": "number", "description": "s, UTC (UNIX time)"},
        "ap_time_boot_ms": {"type": ["number", "null"], "description": "ms, the autopilot's clock"}}}


def _value(v, text: bool):
    if text:
        return "" if v is None else str(v)
    if v is None:
        return None
    if isinstance(v, (bool, np.bool_)):
        return 1 if v else 0
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


class McapWriter:
    """Live MCAP writer of one flight (``exclusive``: refuse an existing file, like the CSV)."""

    def __init__(self, path: str | Path, *, utc_start: str, exclusive: bool = False, flush_every: int = 10):
        from mcap.writer import CompressionType, Writer
        from deploy.log import COLUMNS, TEXT_COLUMNS, UNITS
        self.path = Path(path)
        self._f = open(self.path, "xb" if exclusive else "wb")
        self._w = Writer(self._f, use_chunking=False, compression=CompressionType.NONE)
        self._w.start(profile="", library="diffscale deploy")
        ts = self._w.register_schema(TICK_SCHEMA, "jsonschema", json.dumps(tick_schema()).encode())
        es = self._w.register_schema(EVENT_SCHEMA, "jsonschema", json.dumps(event_schema()).encode())
        meta = {"utc_start": utc_start, "units": json.dumps(UNITS)}
        self._tick = self._w.register_channel(TICK_TOPIC, "json", ts, meta)
        self._event = self._w.register_channel(EVENT_TOPIC, "json", es, {"utc_start": utc_start})
        self._columns, self._text = COLUMNS, set(TEXT_COLUMNS)
        self.n_ticks = self.n_events = 0
        self.flush_every = int(flush_every)

    def row(self, values: dict, utc_s: float | None = None) -> None:
        msg = {c: _value(values.get(c), c in self._text) for c in self._columns}
        t_ns = int(round((utc_s if utc_s is not None else msg["utc_s"] or 0.0) * 1e9))
        self._w.add_message(self._tick, log_time=t_ns, data=json.dumps(msg).encode(), publish_time=t_ns,
                            sequence=self.n_ticks)
        self.n_ticks += 1
        if self.flush_every > 0 and self.n_ticks % self.flush_every == 0:
            self._f.flush()
            os.fsync(self._f.fileno())

    def event(self, rec: dict) -> None:
        t_ns = int(round(float(rec.get("utc_s") or 0.0) * 1e9))
        self._w.add_message(self._event, log_time=t_ns, data=json.dumps(rec).encode(), publish_time=t_ns,
                            sequence=self.n_events)
        self.n_events += 1
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._w.finish()
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
