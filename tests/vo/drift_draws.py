"""Scale drift, ATE and one-map coverage over attitude-noise draws (issue 14), with the harness of
``test_vo_real_tracking.py`` (same loading, same noise model, same main-map rule). Not a test: a
measurement tool, because single draws scatter by several points and a setting has to be judged on
the median and the worst of >= 12 draws, main and variant on the same draws.

    PYTHONPATH=$PWD/src:$PWD python tests/vo/drift_draws.py OUT.json [SEQ ...] [--seeds 0-11]
        [--noise 1.0] [--cfg FIELD=VALUE ...] [--starts 0,25,50 --frames 50] [--focal-scale 1.0]

SEQ: folders of ../shared/data (default tum_fr3_teddy euroc_mh01 kitti_07); ``--cfg`` overrides a
``VOConfig`` field; ``--frames N`` cuts each sequence into N-frame excerpts starting at each of
``--starts`` (comma-separated frame indices; default 0), every excerpt run with every seed (the
KITTI-style goal is stated on 50-frame excerpts); ``--focal-scale X`` gives the VO a camera whose fx and fy are X times
the dataset's (the sensitivity to a calibration error: KITTI's turn drift moves by ~5 points per 1 % of focal length). Prints one line per draw and a summary per sequence; writes all rows to OUT.json.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_vo_real_tracking as H  # noqa: E402
from vo.config import VOConfig  # noqa: E402
from vo.metrics import ate_rmse, scale_drift  # noqa: E402


def _parse(argv):
    out, seqs, seeds, noise, cfg, starts, frames, fscale = argv[0], [], list(range(12)), 1.0, {}, [0], None, 1.0
    i = 1
    while i < len(argv):
        a = argv[i]
        if a == "--seeds":
            lo, hi = argv[i + 1].split("-")
            seeds = list(range(int(lo), int(hi) + 1))
        elif a == "--starts":
            starts = [int(x) for x in argv[i + 1].split(",")]
        elif a == "--frames":
            frames = int(argv[i + 1])
        elif a == "--focal-scale":
            fscale = float(argv[i + 1])
        elif a == "--noise":
            noise = float(argv[i + 1])
        elif a == "--cfg":
            key, val = argv[i + 1].split("=", 1)
            default = getattr(VOConfig(), key)
            cfg[key] = val in ("1", "true", "True") if isinstance(default, bool) else type(default)(val)
        else:
            seqs.append(a)
            i += 1
            continue
        i += 2
    return out, seqs or ["tum_fr3_teddy", "euroc_mh01", "kitti_07"], seeds, noise, cfg, starts, frames, fscale


def main(argv):
    out, seqs, seeds, noise, cfg, starts, frames, fscale = _parse(argv)
    res = {}
    for name in seqs:
        images_all, t_all, cam, gp_all, gR_all = H._load(name)
        cam = dataclasses.replace(cam, fx_px=cam.fx_px * fscale, fy_px=cam.fy_px * fscale)
        rows = []
        for start in starts:
            cut = slice(start, None if frames is None else start + frames)
            images, t, gp, gR = images_all[cut], t_all[cut], gp_all[cut], gR_all[cut]
            for s in seeds:
                t0 = time.time()
                ok, mid, pos, ev = H._run(images, t, cam, gR, noise_deg=noise, seed=s, config=VOConfig(**cfg))
                main_map = H._main_map(ok, mid)
                ate = float(ate_rmse(pos[main_map], gp[main_map]))
                rows.append(dict(seed=s, start=start, frames=len(images),
                                 drift=float(scale_drift(pos[main_map], gp[main_map])), ate_m=ate,
                                 ate_over_path=ate / H._path_length(gp[main_map]),
                                 one_map=float(main_map.mean()), maps=int(len(np.unique(mid[ok]))),
                                 losses=sum(1 for _, n in ev if n == "lost"), wall_s=time.time() - t0))
                print(name, rows[-1], flush=True)
        d = [abs(r["drift"]) for r in rows]
        res[name] = dict(rows=rows, median_abs_drift=float(np.median(d)), worst_abs_drift=float(max(d)),
                         median_ate_over_path=float(np.median([r["ate_over_path"] for r in rows])),
                         median_ate_m=float(np.median([r["ate_m"] for r in rows])),
                         min_one_map=min(r["one_map"] for r in rows))
        print(f"## {name}: median |drift| {100 * np.median(d):.1f} %, worst {100 * max(d):.1f} %, median ATE/path "
              f"{100 * res[name]['median_ate_over_path']:.2f} % ({res[name]['median_ate_m']:.3f} m), one map >= 90 % in "
              f"{sum(r['one_map'] >= 0.9 for r in rows)}/{len(rows)}, >= 95 % in {sum(r['one_map'] >= 0.95 for r in rows)} (min {100 * res[name]['min_one_map']:.0f} %)",
              flush=True)
    Path(out).write_text(json.dumps(dict(config=cfg, seeds=seeds, noise_deg=noise, starts=starts, frames=frames, focal_scale=fscale,
                                          results=res), indent=1))


if __name__ == "__main__":
    main(sys.argv[1:])
