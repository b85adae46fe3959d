"""Helper for test_deploy_runtime.py (run in a subprocess): the study's law under jax.jit, float64.

Usage: python parity_jax_law.py INPUTS.npz OUT.npz — reads pos/vel/valid [B, T, ...] and the
per-sequence LawParams, runs ``diffscale.law.estimator_step`` with ``xp = jax.numpy`` under
``jit(vmap(scan))`` and writes the gain, phase, command and scale sequences.
"""
import sys
import typing

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffscale import law as L  # noqa: E402


def main(inp, out):
    d = np.load(inp, allow_pickle=False)
    types = list(typing.get_type_hints(L.LawStatic).values())
    static = L.LawStatic(*[t(v) for t, v in zip(types, d["static"])])

    def one(pos, vel, valid, prm):
        lp = L.LawParams(*prm)
        s0 = L.init(lp, static, jnp, pos0=pos[0])

        def body(s, x):
            p, v, ok = x
            s, c = L.estimator_step(lp, static, s, L.Measurement(pos=p, vel=v, valid=ok), jnp)
            return s, (c.k, c.phase, c.u_z, c.a_xy, s.scale_est)
        _, ys = jax.lax.scan(body, s0, (pos, vel, valid))
        return ys

    f = jax.jit(jax.vmap(one))
    k, ph, u, a, sc = f(jnp.asarray(d["pos"]), jnp.asarray(d["vel"]), jnp.asarray(d["valid"]),
                        jnp.asarray(d["params"]))
    np.savez(out, k=np.asarray(k), phase=np.asarray(ph), u_z=np.asarray(u), a_xy=np.asarray(a),
             scale=np.asarray(sc), x64=np.asarray(jnp.zeros(()).dtype == jnp.float64))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
