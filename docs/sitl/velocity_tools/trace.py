"""diagnostic: record episodes of a law on a profile; print phase timeline, k, d, |u| max per second."""
import sys, json
import numpy as np
import jax, jax.numpy as jnp
from diffscale import config, rollout, scenarios, law as L
from diffscale.params import read_tuned

prof, lawf = sys.argv[1], sys.argv[2]
scales = [float(x) for x in sys.argv[3].split(",")]
over = dict(a.split("=") for a in sys.argv[4:])
sc = config.load_scenarios(prof)
base = read_tuned(lawf).law if lawf.endswith(".json") else config.load_law(lawf)
law = base
for k, v in over.items():
    t = type(getattr(law, k))
    law = __import__("dataclasses").replace(law, **{k: t(v) if t is not str else v})
print(law)
env = rollout.make_env(sc, law)
ep = scenarios.sample(sc, 7, len(scales))
ep = scenarios.with_overrides(ep, scale=np.array(scales, np.float32))
lp = rollout.law_params(law)
OUT, TR = rollout.run_batch(env, ep, lp, record=True)
quiet = "QUIET" in __import__("os").environ
for i in range(len(scales)):
    e1 = jax.tree.map(lambda x: x[i], ep)
    out = {k: v[i] for k, v in OUT.items()}
    tr = {k: np.asarray(v)[i] for k, v in TR.items()}
    print(f"--- scale {scales[i]} delay {int(e1.delay_steps)} dist {float(e1.scene_distance_m):.2f}: k_up {float(out['k_up']):.3g}"
          f" k_down {float(out['k_down']):.3g} err {float(out['scale_error']):+.3f} t_est {float(out['t_est_s']):.1f}")
    kcr = law.alpha * scales[i]
    dt = float(tr['t_s'][1] - tr['t_s'][0])
    n = int(round(0.5 / dt))
    for j in ([] if quiet else range(0, len(tr['t_s']), n)):
        sl = slice(j, j + n)
        ph = int(tr['phase'][j])
        if ph >= 2 and int(tr['phase'][max(j - n, 0)]) >= 2: break
        print(f"t {tr['t_s'][j]:5.1f} ph {ph} k/a·λ {tr['k'][j]/kcr:5.3f} d {tr['d'][sl].max():.3f} |u|max {np.abs(tr['u_z'][sl]).max():.3f}"
              f" mean|u| {np.abs(tr['u_z'][sl]).mean():.3f} zamp {np.ptp(tr['z_m'][sl])/2:.3f}")
