"""Hover VO benchmark: rendered hover sequences at several wall distances -> table, JSON, PNG.

    python sweeps/vo_benchmark.py --out runs/vo_bench [--duration-s 60] [--distances 2 4 6 8 10]

Writes ``results.json`` (per-distance metrics, resolved config, git revision), ``raw.npz``
(per-frame arrays for ``sweeps/calibrate_vo_noise.py``), ``benchmark.png``, ``config.json``.
Logic lives in :mod:`vo.benchmark`.
"""
from __future__ import annotations

import argparse
import io
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from vo.benchmark import HoverBenchConfig, format_table, plot_benchmark, run_benchmark  # noqa: E402
from vo.io import atomic_savefig, atomic_write_bytes, atomic_write_json, git_revision  # noqa: E402


def save_raw(path, raw: dict):
    buf = io.BytesIO()
    arrays = {f"d{d:g}__{k}": v for d, rec in raw.items() for k, v in rec.items()}
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_raw(path) -> dict:
    z = np.load(path)
    raw: dict = {}
    for key in z.files:
        d, k = key.split("__", 1)
        raw.setdefault(float(d[1:]), {})[k] = z[key]
    return raw


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/vo_benchmark")
    p.add_argument("--duration-s", type=float, default=60.0)
    p.add_argument("--distances", type=float, nargs="+", default=[2.0, 4.0, 6.0, 8.0, 10.0])
    p.add_argument("--rate-hz", type=float, default=30.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads (default 1: one core)")
    p.add_argument("--no-attitude", action="store_true", help="do not pass attitude to the VO")
    p.add_argument("--with-object", action="store_true", help="add a nearer board (paper Fig. 10)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = HoverBenchConfig(distances_m=a.distances, duration_s=a.duration_s, rate_hz=a.rate_hz, seed=a.seed,
                               cv_threads=a.threads, use_attitude=not a.no_attitude, with_object=a.with_object)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    results, raw = run_benchmark(cfg, show_progress=not a.no_progress)
    rev = git_revision()
    results["git_rev"] = rev
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    save_raw(out / "raw.npz", raw)
    atomic_write_json(out / "results.json", results)
    atomic_write_json(out / "config.json", dict(benchmark=results["config"], vo_config=results["vo_config"], git_rev=rev))
    fig = plot_benchmark(results, raw)
    atomic_savefig(fig, out / "benchmark.png", dpi=100)
    print(f"VO hover benchmark, {a.duration_s:g} s per distance at {a.rate_hz:g} Hz, "
          f"{cfg.width_px}x{cfg.height_px}, cv2 threads={a.threads}, opencv {results['opencv']}, git {rev[:10]}")
    print(format_table(results["results"]))
    print(f"wrote {out}/results.json, raw.npz, benchmark.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
