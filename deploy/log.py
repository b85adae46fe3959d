"""Flight log: one CSV row per control tick, flushed every tick; events (JSONL) and ``summary.json``.

One folder per flight: :func:`new_flight_dir` gives ``fly.py`` a new dated folder (or the ``--log`` folder
the caller named, if it is new or empty; a folder holding anything is refused), and ``FlightLog(...,
exclusive=True)`` creates its files only if none exist, so no flight log is ever replaced.

Files in the log directory:

* ``flight_log.csv`` — header + one row per tick (columns :data:`COLUMNS`, units in the names;
  ``frame_t_s`` is the capture time of the VO sample in use, ``frame_new`` 1 on a tick where a new
  camera frame arrived, 0 where the last sample is held).
  Each row is written and flushed to the OS at once, so a crash or SIGKILL of the process loses at
  most the tick being written; ``os.fsync`` runs every ``fsync_every`` ticks (default 10, 0.1 s at
  100 Hz) against power loss.
* ``events.jsonl`` — failsafe and flight-mode events, one JSON object a line, fsynced each.
* ``summary.json`` — written atomically (temp + rename) at the end of the flight, with ``utc_start``,
  ``created_utc`` and the ``git_revision`` of the code (:func:`provenance`).
* ``flight.mcap`` — the same ticks and events as MCAP for Foxglove, written live (:mod:`deploy.mcap_log`).

Every row carries ``utc_s`` (UTC) and ``ap_time_boot_ms`` (the autopilot's clock), so the log lines up
with a PX4 ULog / ArduPilot dataflash log of the same flight; every event carries both as well.

:func:`read_log` reads a (possibly truncated) ``flight_log.csv`` back into numpy columns.
"""
from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import logging
import math
import os
import subprocess
import time
from pathlib import Path

import numpy as np

COLUMNS = ("t_s", "wall_s", "utc_s", "ap_time_boot_ms", "ap_mode", "flight_mode", "phase", "vo_state", "vo_ok", "vo_map_id", "vo_n_tracked",
           "frame_t_s", "frame_new",
           "vo_x", "vo_y", "vo_z", "vo_vx", "vo_vy", "vo_vz", "d", "k", "scale", "law_u_z", "law_a_x", "law_a_y",
           "cmd_u_z", "cmd_a_x", "cmd_a_y", "safety", "events",
           "true_x_m", "true_y_m", "true_z_m", "true_vz_mps")
_log = logging.getLogger(__name__)
TEXT_COLUMNS = ("ap_mode", "flight_mode", "vo_state", "safety", "events")
# what the columns mean, with units (the MCAP schema carries these; deploy/mcap_log.py)
UNITS = {"t_s": "s, flight clock (the autopilot's time_boot_ms / 1000 in lockstep and SITL)",
         "wall_s": "s, companion monotonic clock since the flight began", "utc_s": "s, UTC (UNIX time) of the record",
         "ap_time_boot_ms": "ms, the autopilot's clock (time_boot_ms of the attitude this tick used)",
         "ap_mode": "the autopilot's mode name", "flight_mode": "the flight loop's mode", "phase": "law phase index",
         "vo_state": "VO tracker state", "vo_ok": "1 = VO sample valid", "vo_map_id": "VO map index",
         "vo_n_tracked": "tracked features", "frame_t_s": "s, capture time of the VO sample in use",
         "frame_new": "1 = a new camera frame this tick", "vo_x": "VO units", "vo_y": "VO units", "vo_z": "VO units",
         "vo_vx": "VO units/s", "vo_vy": "VO units/s", "vo_vz": "VO units/s", "d": "law oscillation measure D",
         "k": "law gain (VO units)", "scale": "m per VO unit (λ', λ̂ after the estimate)", "law_u_z": "N",
         "law_a_x": "m/s^2", "law_a_y": "m/s^2", "cmd_u_z": "N (velocity mode: m/s)", "cmd_a_x": "m/s^2",
         "cmd_a_y": "m/s^2", "safety": "safety action", "events": "events of this tick, |-separated",
         "true_x_m": "m, SITL truth", "true_y_m": "m, SITL truth", "true_z_m": "m, SITL truth",
         "true_vz_mps": "m/s, SITL truth"}


def _fmt(v, column: str = "") -> str:
    if v is None:
        return ""
    if column == "utc_s" and isinstance(v, (float, np.floating)):
        return f"{float(v):.3f}"
    if isinstance(v, (bool, np.bool_)):
        return "1" if v else "0"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return "" if not math.isfinite(float(v)) else f"{float(v):.6g}"
    return str(v)


class LogDirError(ValueError):
    """The flight log folder cannot take this flight (it holds another flight's files, or is no folder)."""


def new_flight_dir(log: str | Path | None, root: str | Path = "runs/flight") -> Path:
    """The folder of this flight's log: ``log`` itself if it is new or empty (created), else
    :class:`LogDirError`; ``log=None``: a new folder under ``root`` named by the UTC start time
    (``20250101T120000Z``, ``...-2`` if taken)."""
    if log is not None:
        d = Path(log)
        if d.exists() and not d.is_dir():
            raise LogDirError(f"--log = {str(d)!r}: exists and is not a folder")
        if d.is_dir() and any(d.iterdir()):
            first = sorted(p.name for p in d.iterdir())[0]
            raise LogDirError(f"--log = {str(d)!r}: holds another flight ({first}, ...); every flight needs a new "
                              f"or empty folder (leave --log out for a dated one under {root})")
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise LogDirError(f"--log = {str(d)!r}: cannot create the folder ({e.strerror})") from None
        return d
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    for n in range(1, 1000):
        d = Path(root) / (stamp if n == 1 else f"{stamp}-{n}")
        try:
            d.mkdir(parents=True, exist_ok=False)
            return d
        except FileExistsError:
            continue
        except OSError as e:
            raise LogDirError(f"--log: cannot create {str(d)!r} ({e.strerror})") from None
    raise LogDirError(f"--log: no free folder name under {str(root)!r} for {stamp}")


class FlightLog:
    """Append-only per-tick log in ``log_dir`` (created). Use as a context manager or call :meth:`close`.
    ``exclusive``: refuse (``FileExistsError``) a folder that already holds a flight log, never replace it."""

    def __init__(self, log_dir: str | Path, *, fsync_every: int = 10, exclusive: bool = False, mcap: bool = True):
        self.dir = Path(log_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / "flight_log.csv"
        mode = "x" if exclusive else "w"
        self._f = open(self.path, mode, buffering=1, newline="")      # line-buffered
        try:
            self._ev = open(self.dir / "events.jsonl", mode, buffering=1)
        except BaseException:
            self._f.close()
            raise
        self._w = csv.writer(self._f)
        self._w.writerow(COLUMNS)
        self._f.flush()
        self.fsync_every = int(fsync_every)
        self.n_rows = 0
        self._ap_ms = None
        self.utc_start = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")
        self.mcap = None
        if mcap:                # the MCAP copy is for the tools; a missing package never stops a flight
            try:
                from deploy.mcap_log import McapWriter
                self.mcap = McapWriter(self.dir / "flight.mcap", utc_start=self.utc_start, exclusive=exclusive)
            except ImportError as e:
                _log.warning("no flight.mcap (%s): pip install 'diffscale[deploy]'", e)
            except BaseException:
                self._f.close()
                self._ev.close()
                raise

    def row(self, **values) -> None:
        """Write one tick; unknown keys are an error (a typo must not silently drop a column)."""
        bad = sorted(set(values) - set(COLUMNS))
        if bad:
            raise KeyError(f"log column {bad[0]!r} is unknown (known: {', '.join(COLUMNS)})")
        self._w.writerow([_fmt(values.get(c), c) for c in COLUMNS])
        self._ap_ms = values.get("ap_time_boot_ms")
        if self.mcap is not None:
            self.mcap.row(values)
        self._f.flush()
        self.n_rows += 1
        if self.fsync_every > 0 and self.n_rows % self.fsync_every == 0:
            os.fsync(self._f.fileno())

    def event(self, t_s: float, name: str, detail: str = "") -> None:
        rec = {"t_s": round(float(t_s), 4), "name": name, "detail": detail, "utc_s": round(time.time(), 3),
               "ap_time_boot_ms": self._ap_ms}
        self._ev.write(json.dumps(rec) + "\n")
        self._ev.flush()
        os.fsync(self._ev.fileno())
        if self.mcap is not None:
            self.mcap.event(rec)

    def write_summary(self, summary: dict) -> Path:
        p = self.dir / "summary.json"
        tmp = p.with_suffix(".json.tmp")
        summary = dict(summary)
        summary.setdefault("utc_start", self.utc_start)
        summary.update(provenance())
        tmp.write_text(json.dumps(_jsonable(summary), indent=2, sort_keys=True) + "\n")
        tmp.replace(p)
        return p

    @property
    def closed(self) -> bool:
        return self._f.closed

    def close(self) -> None:
        if self.mcap is not None:
            self.mcap.close()
            self.mcap = None
        for f in (self._f, self._ev):
            if not f.closed:
                f.flush()
                os.fsync(f.fileno())
                f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def provenance() -> dict:
    """``created_utc`` and the git revision of the code that wrote the summary (None outside a checkout)."""
    root = Path(__file__).resolve().parent.parent
    rev = dirty = None
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                             timeout=5).stdout.strip() or None
        if rev:
            dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                        capture_output=True, text=True, timeout=5).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return dict(created_utc=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds"),
                git_revision=rev, git_dirty=dirty)


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return None if not math.isfinite(float(v)) else float(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    return v


def read_log(log_dir_or_csv: str | Path) -> dict:
    """Columns of a flight log as numpy arrays (text columns as object arrays).

    A truncated last line (the process died while writing it) is dropped; columns that a log written
    by an older version lacks come back as NaN (text: "").
    """
    p = Path(log_dir_or_csv)
    if p.is_dir():
        p = p / "flight_log.csv"
    text = p.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    rows = list(csv.reader(io.StringIO(text)))
    header = tuple(rows[0]) if rows else ()
    if not header or header[0] != "t_s" or not set(header) <= set(COLUMNS):
        raise ValueError(f"{p}: not a flight log (header {rows[0] if rows else None!r})")
    body = [r for r in rows[1:] if len(r) == len(header)]
    out = {}
    for c in COLUMNS:                  # a log of an older version lacks some columns: NaN / ""
        if c not in header:
            out[c] = np.array([""] * len(body), dtype=object) if c in TEXT_COLUMNS else np.full(len(body), np.nan)
            continue
        j = header.index(c)
        col = [r[j] for r in body]
        if c in TEXT_COLUMNS:
            out[c] = np.array(col, dtype=object)
        else:
            out[c] = np.array([float(x) if x != "" else np.nan for x in col])
    return out


def read_events(log_dir: str | Path) -> list:
    p = Path(log_dir) / "events.jsonl"
    if not p.exists():
        return []
    out = []
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return out
