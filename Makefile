# btfscan: `make demo`, `make test`, `make bench`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench venv clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(PY) -m btfscan.demo --out demo-output

test: $(STAMP)
	$(PY) -m pytest -n 2 tests src/btfscan

bench: $(STAMP)
	$(PY) -m benchmarks.run --out bench-results

clean:
	rm -rf $(VENV) demo-output bench-results
