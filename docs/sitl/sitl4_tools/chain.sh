#!/bin/bash
# The issue-12 chain (Makefile sitl-artifact) timed per step, outputs in runs/sitl4 (not deploy/); load sampled every 30 s.
set -e
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
export PYTHONPATH=$PWD/src:$PWD
PY=${PY:-.venv/bin/python}
O=runs/sitl4; mkdir -p $O
date -u +%s > $O/t0
(while true; do echo "$(date -u +%T) $(cut -d' ' -f1-3 /proc/loadavg)"; sleep 30; done) > $O/load.log &
LP=$!
/usr/bin/time -v -o $O/time_identify.txt nice $PY -m deploy.identify --vehicle sim --sim-camera-fps 30 --sim-camera-latency-ms 50 --out $O/ident > $O/identify.log 2>&1
/usr/bin/time -v -o $O/time_tune.txt nice $PY sweeps/tune_thresholds.py --scenarios $O/ident/vehicle_profile.toml --out $O/tune --overwrite > $O/tune.log 2>&1
/usr/bin/time -v -o $O/time_freeze.txt nice $PY -m deploy.freeze $O/tune/tuned_params.json --out $O/A.json > $O/freeze.log 2>&1
date -u +%s > $O/t1
kill $LP
echo done
