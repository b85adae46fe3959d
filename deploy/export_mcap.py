"""``python -m deploy.export_mcap LOGDIR [--out FILE]``: ``flight.mcap`` from an older flight log
(``flight_log.csv`` + ``events.jsonl``), the same channels and schemas as the live file (deploy/mcap_log.py).

Logs written before ``utc_s`` was logged get their UTC times from ``summary.json``'s ``utc_start`` or, without
one, from the CSV's modification time less its last ``wall_s``; an existing output file is refused.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import sys
from pathlib import Path

from deploy.log import COLUMNS, TEXT_COLUMNS, read_events, read_log


def _utc0(log_dir: Path, wall_s) -> float:
    s = log_dir / "summary.json"
    if s.exists():
        start = json.loads(s.read_text()).get("utc_start")
        if start:
            return dt.datetime.fromisoformat(start).timestamp()
    last = float(wall_s[-1]) if len(wall_s) and math.isfinite(float(wall_s[-1])) else 0.0
    return (log_dir / "flight_log.csv").stat().st_mtime - last


def export(log_dir: str | Path, out: str | Path | None = None) -> Path:
    from deploy.mcap_log import McapWriter
    d = Path(log_dir)
    L = read_log(d)
    out = Path(out) if out is not None else d / "flight.mcap"
    utc0 = _utc0(d, L["wall_s"])
    w = McapWriter(out, utc_start=dt.datetime.fromtimestamp(utc0, dt.timezone.utc).isoformat(), exclusive=True)
    try:
        for i in range(len(L["t_s"])):
            row = {c: L[c][i] for c in COLUMNS}
            for c in TEXT_COLUMNS:
                row[c] = str(row[c])
            utc = float(row["utc_s"]) if math.isfinite(float(row["utc_s"])) else utc0 + float(row["wall_s"])
            row["utc_s"] = utc
            w.row(row, utc_s=utc)
        t_first = float(L["t_s"][0]) if len(L["t_s"]) else 0.0
        for e in read_events(d):
            e = dict(e)
            e.setdefault("utc_s", utc0 + float(e.get("t_s", 0.0)) - t_first)
            e.setdefault("ap_time_boot_ms", None)
            w.event(e)
    finally:
        w.close()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.export_mcap", description=__doc__.split("\n\n")[0])
    ap.add_argument("log_dir")
    ap.add_argument("--out", default=None, help="output file (default LOGDIR/flight.mcap)")
    args = ap.parse_args(argv)
    try:
        p = export(args.log_dir, args.out)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
