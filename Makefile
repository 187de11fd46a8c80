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

run: setup
	$(BEVENV) rollout --episodes 2 --steps 100 --out runs/rollout

test: setup
	$(PY) -m pytest

bench: setup
	$(BEVENV) bench --steps 200

clean:
	rm -rf $(VENV) runs *.egg-info
