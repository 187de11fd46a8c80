# Fresh machine: `make run` (set up, then a short closed-loop evaluation) or `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
BEVENV := $(VENV)/bin/bevenv

.PHONY: setup run test bench table clean

setup: $(VENV)/.installed

# torch first, pinned to the CPU build on this disk: a bare `torch` requirement would pull
# a multi-GB CUDA build. The project's own range (pyproject.toml) is wider.
$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[test]"
	touch $@

# The default stack: the best camera-only row of the paper table by validation
# (docs/prediction_table.md), i.e. the committed hivt checkpoint behind its map model.
# --overwrite: runs/main is this target's own output, redone when the code or a checkpoint changed.
PERCEPTION := checkpoints/streammapnet.pt
STACK := hivt
TEST_SEED := 2000000  # episode seeds of the test split (bevenv.dataset.SPLIT_SEED_OFFSET): never trained on

run: setup
	$(BEVENV) eval --scenarios Roundabout,Intersection,TownTest --predictors $(STACK),constant_velocity \
		--perception $(PERCEPTION) --seed $(TEST_SEED) --episodes 2 --steps 120 --workers 2 --overwrite --out runs/main
	$(BEVENV) eval --closed-loop --scenarios Roundabout,Intersection --planners reference,pdm --predictors $(STACK),constant_velocity \
		--perception $(PERCEPTION) --seed $(TEST_SEED) --latency none,300 --episodes 2 --steps 100 --workers 2 --overwrite --out runs/main/closed_loop

# The tests run with the Ray extra too, so the Ray backend's tests run rather than skip
# (22 s more on a fresh venv, measured; the core install stays without Ray).
$(VENV)/.ray: $(VENV)/.installed
	$(PY) -m pip install --quiet -e ".[test,ray]"
	touch $@

test: setup $(VENV)/.ray
	$(PY) -m pytest

MAP_MODELS := maptr maptrv2 maptrv2-cl streammapnet

# The prediction datasets (each command resumes, so a second run costs nothing): episodes
# per scenario, 200 steps; Town draws a new map of the dataset's split every episode
# (docs/prediction.md, "Data": 20,942 training samples, 200 Town maps; 8,565 scored test agents).
PRED_DATA := $(BEVENV) generate --steps 200 --stride 1 --workers 2
data/pred_test/manifest.json: | setup
	$(PRED_DATA) --scenarios Roundabout,Intersection,TownTest --episodes 14,20,24 --split test --out data/pred_test
data/pred_val/manifest.json: | setup
	$(PRED_DATA) --scenarios Roundabout,Intersection,TownVal --episodes 6,8,12 --split val --out data/pred_val
data/pred_train/manifest.json: | setup
	$(PRED_DATA) --scenarios Roundabout,Intersection,Town --episodes 70,90,200 --split train --out data/pred_train

# Every timing is a ratio measured side by side in one run, one torch thread per model:
# encoder per stage (reference vs fast), the simulator (raw highway-env vs bevenv, 20/50/100
# vehicles), the default stack's closed-loop step and eval throughput (1 vs 4 envs), the
# runtime claim (decode vs direct path, fast encoder).
bench: setup data/pred_test/manifest.json
	OMP_NUM_THREADS=1 $(BEVENV) bench-map --checkpoints checkpoints/maptr.pt,checkpoints/maptrv2.pt,checkpoints/maptrv2-cl.pt,checkpoints/streammapnet.pt --threads 1
	OMP_NUM_THREADS=1 $(BEVENV) bench --steps 200 --vehicles 20,50,100
	OMP_NUM_THREADS=1 $(BEVENV) bench-loop --perception $(PERCEPTION) --predictor $(STACK)
	OMP_NUM_THREADS=1 $(BEVENV) bench-stack --map-checkpoints checkpoints/maptr.pt,checkpoints/maptrv2.pt,checkpoints/maptrv2-cl.pt,checkpoints/streammapnet.pt
	OMP_NUM_THREADS=1 $(BEVENV) bench-train --data data/pred_test

# The paper's table (docs/prediction_table.md): the map models' features on the three splits,
# then every row trained to convergence on validation, 3 seeds, two runs at a time, and the
# learning curve; resumable (run it again to continue). Then the prediction figure of seed 0.
TABLE_MAP_MODELS := streammapnet
TABLE_RUNS := runs/paper_table
FIGURE_MODEL := $(firstword $(TABLE_MAP_MODELS))
comma := ,
table: setup data/pred_test/manifest.json data/pred_train/manifest.json data/pred_val/manifest.json
	for m in $(TABLE_MAP_MODELS); do $(BEVENV) cache-features --checkpoint checkpoints/$$m.pt --data data/pred_test,data/pred_val,data/pred_train --workers 2; done
	OMP_NUM_THREADS=1 $(BEVENV) paper-table --train data/pred_train --val data/pred_val --test data/pred_test \
		--configs $(subst $() ,$(comma),$(TABLE_MAP_MODELS)) --workers 2 --out $(TABLE_RUNS)
	$(BEVENV) prediction-figure --features data/pred_test/features/$(FIGURE_MODEL) --checkpoints \
		$(TABLE_RUNS)/no-map-model/gt-map/seed0/best.pt,$(TABLE_RUNS)/$(FIGURE_MODEL)/baseline/seed0/best.pt,$(TABLE_RUNS)/$(FIGURE_MODEL)/bev/seed0/best.pt,$(TABLE_RUNS)/$(FIGURE_MODEL)/bev-agent/seed0/best.pt

clean:
	rm -rf $(VENV) runs *.egg-info
