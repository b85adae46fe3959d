#!/usr/bin/env python3
"""Where the closed-loop tick spends its time: timing of variants, and a device profile by kernel.

    python sweeps/profile_step.py [--batch 65536] [--duration-s 10] [--variants default,substeps=1,...]
        [--trace] [--out DIR]

Each variant is ``name`` or ``key=value[+key=value...]`` over: ``substeps`` (physics substeps per
tick), ``unroll`` (ticks per time-loop iteration), ``eulerdamp=on`` (MuJoCo's implicit-damping
refactorization back on, as before it was disabled), ``jacobian=dense|sparse`` (MJX's mass-matrix
factorization: dense = cuSOLVER/LAPACK Cholesky and triangular solves, sparse = MJX's own LDL).
Every variant runs the same episodes at the same batch (``bench.mjx_forward``); the table gives
M env-steps/s, the ratio to the first variant and compile time, and checks the per-episode results
against the first variant with the same substeps.

``--trace`` records a ``jax.profiler`` trace of the first variant (run again: its warm-up and one
timed call) and sums the device time by kernel (XLA fusions, cuSOLVER/cuBLAS calls, copies), so a
change can be aimed at what costs (this is how the batched dense Cholesky was found: 44 % of an
H100's time per tick). Writes
``DIR/profile.json`` (and the raw trace under ``DIR/trace/``).
"""
import argparse
import collections
import gzip
import json
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


_CHOICES = {"eulerdamp": ("on", "off"), "jacobian": ("dense", "sparse")}


def parse_variant(text: str) -> dict:
    """``default`` or ``key=value[+key=value...]``; a bad part raises SystemExit naming it."""
    v = {"substeps": 0, "unroll": 1, "eulerdamp": "off", "jacobian": "model"}
    if text == "default":
        return v
    for part in text.split("+"):
        k, _, val = part.partition("=")
        ok = k in v and (val in _CHOICES[k] if k in _CHOICES else val.isdigit() and int(val) >= 1)
        if not ok:
            raise SystemExit(f"--variants: {part!r}: expected substeps=N, unroll=N (N >= 1), eulerdamp=on|off "
                             "or jacobian=dense|sparse")
        v[k] = val if k in _CHOICES else int(val)
    return v


def build(v: dict, duration_s: float):
    from diffscale import bench, rollout
    from diffscale.config import LawConfig
    sc = bench.scenario_for(duration_s)
    veh = bench.vehicle_with_substeps(sc, v["substeps"])
    env = rollout.make_env(sc, LawConfig(alpha=10.0), vehicle=veh, scan_unroll=v["unroll"])
    if v["eulerdamp"] == "on" or v["jacobian"] != "model":
        import mujoco
        from mujoco import mjx
        from diffscale.vehicle import mjcf
        xml = mjcf(veh)
        if v["eulerdamp"] == "on":      # the MJCF as it was: MJX refactors M every Euler step
            xml = xml.replace(' eulerdamp="disable"', "")
        if v["jacobian"] != "model":    # dense: cuSOLVER Cholesky + triangular solves; sparse: MJX's own LDL
            xml = re.sub(r' jacobian="\w+"', "", xml).replace("<option ", f'<option jacobian="{v["jacobian"]}" ')
        mj = mujoco.MjModel.from_xml_string(xml)
        env.__dict__["mj"] = mj                     # cached_property slots of the frozen dataclass
        env.__dict__["mx"] = mjx.put_model(mj)
        env.__dict__["template"] = mjx.make_data(env.__dict__["mx"])
    return sc, rollout.materialize(env)


def time_variant(v: dict, batch: int, duration_s: float, repeats: int = 2):
    """``bench.mjx_forward`` of the variant on one device; returns ``(row, per-episode outputs)``."""
    import jax
    from diffscale import bench, rollout
    sc, env = build(v, duration_s)
    rollout._batched_fn.cache_clear()          # variants may compare equal as Env (eulerdamp, jacobian)
    r = bench.mjx_forward(sc, env.law_cfg, batch, devices=jax.devices()[:1], repeats=repeats, env=env)
    out = r.pop("out")
    return {"n_substeps": r["n_substeps"], "unroll": r["scan_unroll"], "eulerdamp": v["eulerdamp"],
            "jacobian": v["jacobian"], "batch": batch, "ticks": r["horizon_steps"], "compile_s": r["compile_s"],
            "run_s": r["run_s"], "env_steps_per_s": r["env_steps_per_s"]}, out


def summarize_trace(trace_dir: Path, top: int = 30) -> list:
    files = sorted(trace_dir.rglob("*.trace.json.gz")) + sorted(trace_dir.rglob("perfetto_trace.json.gz"))
    if not files:
        return []
    with gzip.open(files[0], "rt") as f:
        tr = json.load(f)
    events = tr["traceEvents"] if isinstance(tr, dict) else tr
    pid_names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
                 if e.get("ph") == "M" and e.get("name") == "process_name"}
    dev = {p for p, n in pid_names.items() if "/device:" in n and "CPU" not in n.upper()}
    by_kernel = collections.Counter()
    total = 0.0
    for e in events:
        if e.get("ph") != "X" or (dev and e.get("pid") not in dev):
            continue
        dur = float(e.get("dur", 0.0))
        by_kernel[re.sub(r"\.\d+$", "", e.get("name", "?"))] += dur
        total += dur
    return [{"kernel": k, "us": us, "share": us / total if total else 0.0} for k, us in by_kernel.most_common(top)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=65536)
    ap.add_argument("--duration-s", type=float, default=10.0)
    ap.add_argument("--variants", default="jacobian=dense,default,unroll=4,substeps=1,substeps=1+unroll=4")
    ap.add_argument("--trace", action="store_true")
    ap.add_argument("--out", default="runs/profile_step")
    args = ap.parse_args(argv)
    import jax
    import numpy as np
    from diffscale import bench, io as dio
    texts = [t for t in args.variants.split(",") if t]
    info = bench.device_info()
    print(f"device: {info['device_kind']} ({info['platform']}), jax {info['jax']}, batch {args.batch}, "
          f"{args.duration_s:g} s episodes", flush=True)
    rows, ref_out = [], {}
    for text in texts:
        r, out = time_variant(parse_variant(text), args.batch, args.duration_s)
        r["variant"] = text
        key = r["n_substeps"]
        if key in ref_out:
            base = ref_out[key]
            r["same_results"] = bool(all(np.allclose(base[k], out[k], rtol=1e-4, atol=1e-6, equal_nan=True)
                                         for k in out))
        else:
            ref_out[key] = out
            r["same_results"] = None
        rows.append(r)
        print(f"  {text:<28} {r['env_steps_per_s'] / 1e6:8.2f} M env-steps/s  compile {r['compile_s']:5.1f} s",
              flush=True)
    ref = rows[0]["env_steps_per_s"]
    print(f"\n{'variant':<28}{'substeps':>9}{'unroll':>7}{'Menv-steps/s':>14}{'x first':>9}{'compile s':>11}"
          f"{'same results':>14}")
    for r in rows:
        print(f"{r['variant']:<28}{r['n_substeps']:>9}{r['unroll']:>7}{r['env_steps_per_s'] / 1e6:>14.2f}"
              f"{r['env_steps_per_s'] / ref:>9.2f}{r['compile_s']:>11.1f}{str(r['same_results']):>14}")
    kernels = []
    out_dir = Path(args.out)
    if args.trace:        # the first variant again, recorded (warm-up and one timed call: kernel shares)
        tdir = out_dir / "trace"
        with jax.profiler.trace(str(tdir), create_perfetto_trace=True):
            time_variant(parse_variant(texts[0]), args.batch, args.duration_s, repeats=1)
        kernels = summarize_trace(tdir)
        print(f"\ndevice time by kernel ({rows[0]['variant']}):")
        for k in kernels:
            print(f"  {100 * k['share']:5.1f} %  {k['us'] / 1e3:9.1f} ms  {k['kernel']}")
    dio.write_json_atomic(out_dir / "profile.json", {"device": info, "git_rev": dio.git_rev(), "rows": rows,
                                                     "kernels": kernels, "args": vars(args)})
    print(f"\nwrote {out_dir / 'profile.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
