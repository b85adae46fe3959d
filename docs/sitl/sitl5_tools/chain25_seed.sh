#!/bin/bash
# sitl5: the 25/100 sliding chain re-tuned with the 0.5 Hz thrust growth-band floor, on the SAME identified profile as
# the sitl4/cam25 sliding chain (deploy.identify does not read the twin's band), then the same 18 held-out flights.
set -e
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
export PYTHONPATH=$PWD/src:$PWD
PY=${PY:-/work/main/.venv/bin/python}
O=runs/sitl5_seed${SEED:-1}; mkdir -p $O
P=docs/sitl/heldout_cam25_c25s_vehicle_profile.toml
date -u +%s > $O/t0
/usr/bin/time -v -o $O/time_tune.txt nice $PY sweeps/tune_thresholds.py --scenarios $P --out $O/tune --overwrite --seed ${SEED:-1} > $O/tune.log 2>&1
/usr/bin/time -v -o $O/time_freeze.txt nice $PY -m deploy.freeze $O/tune/tuned_params.json --out $O/A25.json > $O/freeze.log 2>&1
date -u +%s > $O/t1
nice $PY sweeps/sitl_eval.py --artifact $O/A25.json --scales 0.35,1.2,4.5 --distances 2.5,6.5 --seeds 7575 --jobs 1 --out $O/f7575 -- --sim-camera-fps 25 --sim-camera-latency-ms 100 > $O/f7575.log 2>&1
nice $PY sweeps/sitl_eval.py --artifact $O/A25.json --scales 0.3,0.7,2.0,5.0 --distances 2.0,4.5,7.0 --seeds 7576 --jobs 1 --out $O/f7576 -- --sim-camera-fps 25 --sim-camera-latency-ms 100 > $O/f7576.log 2>&1
date -u +%s > $O/t2
echo done
