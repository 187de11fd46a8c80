# Fresh machine: `make run` (set up, then a short closed-loop evaluation) or `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
BEVENV := $(VENV)/bin/bevenv

.PHONY: setup run test bench clean

setup: $(VENV)/.installed

# torch first, pinned to the CPU build on this disk: a bare `torch` requirement would pull
# a multi-GB CUDA build. The project's own range (pyproject.toml) is wider.
$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[test]"
	touch $@

# No trained perception/prediction stack exists yet: the main job evaluates the baselines
# that need no training (constant velocity; lane following on the privileged GT map).
run: setup
	@echo "bevenv: no trained stack yet -- evaluating the non-learned baselines"
	$(BEVENV) eval --scenarios Highway,Roundabout,Intersection --predictors constant_velocity,lane_following \
		--episodes 3 --steps 150 --workers 2 --out runs/main
	$(BEVENV) eval --closed-loop --scenarios Highway,Roundabout,Intersection --predictors constant_velocity,lane_following \
		--latency none,300 --episodes 3 --steps 150 --workers 2 --out runs/main/closed_loop

test: setup
	$(PY) -m pytest

bench: setup
	$(BEVENV) bench --steps 200

clean:
	rm -rf $(VENV) runs *.egg-info
