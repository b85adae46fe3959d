#!/bin/bash
# velocity chain as make sitl-artifact-velocity, outputs under runs/$1 (tag)
set -e
T=$1; shift
P="env PYTHONPATH=$PWD/src:$PWD nice -n 5 /work/main/.venv/bin/python"
CAMERA="--sim-camera-fps 30 --sim-camera-latency-ms 50"
mkdir -p runs/$T
$P -m deploy.freeze --write-provisional runs/$T/base.json --control velocity
$P -m deploy.freeze runs/$T/base.json --out runs/$T/base_artifact.json
$P -m deploy.identify --vehicle sim --vehicle-control velocity --artifact runs/$T/base_artifact.json $CAMERA --out runs/$T/ident
$P sweeps/tune_thresholds.py --scenarios runs/$T/ident/vehicle_profile.toml --out runs/$T/tune --overwrite "$@"
$P -m deploy.freeze runs/$T/tune/tuned_params.json --out runs/$T/artifact.json
