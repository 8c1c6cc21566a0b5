# Two commands do all the set-up on a fresh clone:
#   make demo   - install, render the synthetic endoscope set, adapt the shipped mini foundation
#                 models to it (configs/demo.py) and evaluate zero-shot against adapted
#   make test   - install the test references and run the default (non-slow) test suite
# make foundation re-creates the shipped mini foundation models (endofast3r_jax/data/foundation).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
DEMO_DIR ?= runs/demo
DATA_DIR ?= data/endoscope
FOUNDATION_DATA ?= data/foundation
FOUNDATION_POSE_DATA ?= data/foundation_pose
FOUNDATION ?= endofast3r_jax/data/foundation
SIZE := --height 128 --width 160

.PHONY: demo test test-slow install install-dev benchmarks foundation

$(VENV)/.installed: requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed requirements-dev.txt requirements-nodeps.txt
	$(PY) -m pip install -q -r requirements-dev.txt
	$(PY) -m pip install -q --no-deps -r requirements-nodeps.txt
	touch $@

install: $(VENV)/.installed
install-dev: $(VENV)/.installed-dev

$(DATA_DIR)/synthetic.json: | $(VENV)/.installed
	$(PY) -m endofast3r_jax.data.synthetic --domain endoscope --out $(DATA_DIR) $(SIZE) \
	  --held_out_frames 450

$(FOUNDATION_DATA)/synthetic.json: | $(VENV)/.installed
	$(PY) -m endofast3r_jax.data.synthetic --domain foundation --out $(FOUNDATION_DATA) $(SIZE)

$(FOUNDATION_POSE_DATA)/synthetic.json: | $(VENV)/.installed
	$(PY) -m endofast3r_jax.data.synthetic --domain foundation --out $(FOUNDATION_POSE_DATA) $(SIZE) \
	  --sequences 80 --frames 24

demo: install $(DATA_DIR)/synthetic.json
	$(PY) train.py --config configs/demo.py --workdir $(DEMO_DIR) --config.data.root=$(DATA_DIR)
	$(PY) eval.py --config configs/demo.py --checkpoint $(DEMO_DIR) --config.data.root=$(DATA_DIR) \
	  --dav2_checkpoint $(FOUNDATION)/depth_anything_v2_mini.safetensors \
	  --reloc3r_checkpoint $(FOUNDATION)/reloc3r_mini.safetensors

foundation: install $(FOUNDATION_DATA)/synthetic.json $(FOUNDATION_POSE_DATA)/synthetic.json
	$(PY) -m endofast3r_jax.foundation --config configs/demo.py --data $(FOUNDATION_DATA) \
	  --pose_data $(FOUNDATION_POSE_DATA) --out $(FOUNDATION)

test: install-dev
	$(PY) -m pytest -q -m "not slow" -n 2 --dist loadfile --no-loadscope-reorder

test-slow: install-dev
	$(PY) -m pytest -q -m slow

benchmarks: install-dev
	for b in benchmarks/*.py; do $(PY) $$b; done
