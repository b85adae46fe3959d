"""Peak memory of one gradient step of the tuning objective (the issue's 4096 episodes x 60 s at 100 Hz).

    python sweeps/tune_memory_probe.py [--episodes 4096] [--duration-s 60] [--remat-ticks 300] [--run]

Prints XLA's compiled memory analysis (temp + argument bytes) and, with ``--run``, executes the step and
prints the device's peak bytes in use and the step's wall time. Writes nothing.
"""
from __future__ import annotations

import argparse
import json
import time


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=4096)
    p.add_argument("--duration-s", type=float, default=60.0)
    p.add_argument("--remat-ticks", type=int, default=300)
    p.add_argument("--run", action="store_true")
    a = p.parse_args(argv)
    import dataclasses
    import jax
    import jax.numpy as jnp
    from diffscale import config, tune
    tc = dataclasses.replace(tune.PRESETS["gpu"], episodes=a.episodes, train_duration_s=a.duration_s,
                             remat_ticks=a.remat_ticks)
    r = tune.Runner(config.ScenarioConfig(duration_s=a.duration_s), config.LawConfig(alpha=10.0), tc)
    th = jnp.asarray(r.space.theta0(r.base), jnp.float32)
    ep = r.episodes("train", a.episodes)
    t0 = time.perf_counter()
    comp = r.grad_fn().lower(th, ep, jnp.float32(0.1)).compile()
    ma = comp.memory_analysis()
    out = {"episodes": a.episodes, "duration_s": a.duration_s, "remat_ticks": a.remat_ticks,
           "compile_s": time.perf_counter() - t0, "device": str(jax.devices()[0].device_kind),
           "temp_bytes": getattr(ma, "temp_size_in_bytes", None),
           "argument_bytes": getattr(ma, "argument_size_in_bytes", None),
           "output_bytes": getattr(ma, "output_size_in_bytes", None)}
    if a.run:
        t0 = time.perf_counter()
        (j, _), g = comp(th, ep, jnp.float32(0.1))
        g.block_until_ready()
        out["step_s"] = time.perf_counter() - t0
        out["env_steps_per_s"] = a.episodes * a.duration_s * 100 / out["step_s"]
        stats = jax.devices()[0].memory_stats() or {}
        out["peak_bytes_in_use"] = stats.get("peak_bytes_in_use")
        out["loss"] = float(j)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
