"""Calibrate the study's VO noise model from hover VO runs and write the scenario TOML.

    python sweeps/calibrate_vo_noise.py --out runs/vo_noise.toml [--benchmark DIR] [--scenario-base FILE.toml]
        [--duration-s 60] [--distances 2 4 6 8 10]

With ``--benchmark DIR`` it reads ``DIR/raw.npz`` written by ``sweeps/vo_benchmark.py``;
otherwise it runs the hover benchmark first. Fit method: :mod:`vo.noise_fit`.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from vo.io import atomic_write_json, atomic_write_text, git_revision  # noqa: E402
from vo.noise_fit import fit_noise_model, load_scenario_base, noise_toml  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/vo_noise.toml", help="TOML to write")
    p.add_argument("--benchmark", help="folder with raw.npz from sweeps/vo_benchmark.py")
    p.add_argument("--scenario-base", help="TOML to copy [scenarios] from")
    p.add_argument("--duration-s", type=float, default=60.0)
    p.add_argument("--distances", type=float, nargs="+", default=[2.0, 4.0, 6.0, 8.0, 10.0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--min-speed-mps", type=float, default=0.02)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        base = load_scenario_base(a.scenario_base) if a.scenario_base else None
        if a.benchmark:
            from vo_benchmark import load_raw
            path = Path(a.benchmark) / "raw.npz"
            if not path.is_file():
                raise FileNotFoundError(f"--benchmark: {path} not found (run sweeps/vo_benchmark.py --out {a.benchmark})")
            raw = load_raw(path)
        else:
            from vo.benchmark import HoverBenchConfig, run_benchmark
            cfg = HoverBenchConfig(distances_m=a.distances, duration_s=a.duration_s, seed=a.seed)
            _, raw = run_benchmark(cfg, show_progress=not a.no_progress)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    fit = fit_noise_model(raw, a.min_speed_mps)
    text = noise_toml(fit, base)
    out = Path(a.out)
    atomic_write_text(out, text)
    atomic_write_json(out.with_suffix(".fit.json"), dict(fit, git_rev=git_revision(),
                                                         source=a.benchmark or "fresh benchmark run"))
    print(text)
    print(f"wrote {out} and {out.with_suffix('.fit.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
