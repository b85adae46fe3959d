# Two commands do everything on a fresh machine with only Python:
#   make demo   -> creates .venv, installs diffscale[all], runs the main job on its embedded default config
#   make test   -> creates .venv, installs diffscale[all], runs the test suite
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test venv clean sitl-artifact sitl-artifact-velocity twin

# The SITL artifacts, made by the pipeline a real vehicle goes through (README "Fly a new vehicle"):
# identify the SITL vehicle -> tune on its profile -> freeze. CAMERA sets the SITL camera it is made for.
CAMERA ?= --sim-camera-fps 30 --sim-camera-latency-ms 50

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[all]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/python sweeps/tune_thresholds.py --out runs/demo --resume

test: $(STAMP)
	@$(BIN)/python -m pytest -q -n auto --maxprocesses 4 --dist loadgroup tests; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing on purpose"; exit 1; fi; exit $$rc

sitl-artifact: $(STAMP)
	$(BIN)/python -m deploy.identify --vehicle sim $(CAMERA) --out runs/sitl_ident
	$(BIN)/python sweeps/tune_thresholds.py --scenarios runs/sitl_ident/vehicle_profile.toml --out runs/sitl_tune --overwrite
	$(BIN)/python -m deploy.freeze runs/sitl_tune/tuned_params.json --out deploy/estimator_sitl.json

sitl-artifact-velocity: $(STAMP)
	$(BIN)/python -m deploy.freeze --write-provisional runs/sitl_ident_v_base.json --control velocity
	$(BIN)/python -m deploy.freeze runs/sitl_ident_v_base.json --out runs/sitl_ident_v_base_artifact.json
	$(BIN)/python -m deploy.identify --vehicle sim --vehicle-control velocity --artifact runs/sitl_ident_v_base_artifact.json $(CAMERA) --out runs/sitl_ident_v
	$(BIN)/python sweeps/tune_thresholds.py --scenarios runs/sitl_ident_v/vehicle_profile.toml --out runs/sitl_tune_v --overwrite
	$(BIN)/python -m deploy.freeze runs/sitl_tune_v/tuned_params.json --out deploy/estimator_sitl_velocity.json

# twin agreement tables (fixed-gain K_cr/λ, SITL vs study): realism off, then on with the identified profile
twin: $(STAMP)
	$(BIN)/python -m deploy.twin $(CAMERA) --sim-realism off --out runs/twin_off
	$(BIN)/python -m deploy.twin $(CAMERA) --sim-realism on --profile runs/sitl_ident/vehicle_profile.toml --out runs/twin_on

clean:
	rm -rf $(VENV) runs
