# Two commands do all the set-up on a fresh clone:
#   make demo   - install, generate the synthetic dataset, train configs/demo.py and evaluate it
#   make test   - install the test references and run the default (non-slow) test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
DEMO_DIR ?= runs/demo
DATA_DIR ?= data/synthetic

.PHONY: demo test test-slow install install-dev benchmarks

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
	$(PY) -m endofast3r_jax.data.synthetic --out $(DATA_DIR)

demo: install $(DATA_DIR)/synthetic.json
	$(PY) train.py --config configs/demo.py --workdir $(DEMO_DIR) --config.data.root=$(DATA_DIR)
	$(PY) eval.py --config configs/demo.py --checkpoint $(DEMO_DIR) --config.data.root=$(DATA_DIR)

test: install-dev
	$(PY) -m pytest -q -m "not slow"

test-slow: install-dev
	$(PY) -m pytest -q -m slow

benchmarks: install-dev
	for b in benchmarks/*.py; do $(PY) $$b; done
