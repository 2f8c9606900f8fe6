# btfscan: `make demo`, `make test`, `make bench`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# btf-extractor (the reference reader of Bonn's UBO2014 files) needs numpy<2 and a Cython<0.30 build
# without build isolation, so it lives in its own environment; tests/test_ubo2014.py runs it.
UBO_VENV := .venv-ubo
UBO_STAMP := $(UBO_VENV)/.installed

# Browser tests drive Debian's chromium with Playwright (Playwright cannot download its own browser here).
CHROMIUM := /usr/bin/chromium
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: demo test bench fuzz venv ubo-venv browser clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

$(UBO_STAMP):
	$(PYTHON) -m venv $(UBO_VENV)
	$(UBO_VENV)/bin/python -m pip install -q --upgrade pip
	$(UBO_VENV)/bin/python -m pip install -q 'numpy<2' 'Cython<0.30' poetry-core setuptools wheel
	$(UBO_VENV)/bin/python -m pip install -q --no-build-isolation btf-extractor==1.7.0
	touch $(UBO_STAMP)

ubo-venv: $(UBO_STAMP)

$(CHROMIUM):
	$(SUDO) apt-get update -q
	DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -q chromium

browser: $(CHROMIUM)

demo: $(STAMP)
	$(VENV)/bin/btfscan demo --out demo-output --force

test: $(STAMP) $(UBO_STAMP) $(CHROMIUM)
	$(PY) -m pytest -n 2 --dist loadgroup tests src/btfscan

# every reader fuzzed (10^5 cases in all) and SIGKILL of the writing commands (tests/fuzz.py); prints the counts
fuzz: $(STAMP)
	$(PY) -m tests.fuzz --cases 100000 --kills 10 --json fuzz-results.json

bench: $(STAMP) $(UBO_STAMP) $(CHROMIUM)
	$(PY) -m benchmarks.run --out bench-results

clean:
	rm -rf $(VENV) $(UBO_VENV) demo-output bench-results
