# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
# TORCH_SPEC picks the torch build (default: the CPU build, which this project's CI machines have on
# disk). GPU users: install your CUDA torch into .venv first, or run `make TORCH_SPEC=torch==X.Y.Z ...`.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo_out

.PHONY: demo test test-browser install bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m cut3r_train.demo --out $(DEMO_OUT)

test: $(STAMP)
	$(PY) -m pytest -q -m "not gpu and not slow" --durations=15

# The real-browser viewer test: headless Chromium from the system packages (never a browser download),
# driven by Playwright. Installs both where missing, then runs the tests marked `browser`.
SUDO := $(shell [ "$$(id -u)" -eq 0 ] || echo sudo)
test-browser: $(STAMP)
	test -x /usr/bin/chromium || command -v chromium >/dev/null 2>&1 || \
		($(SUDO) apt-get update && $(SUDO) apt-get install -y chromium)
	$(PY) -c "import playwright" 2>/dev/null || $(PY) -m pip install -q "playwright>=1.40"
	$(PY) -m pytest -q -m browser tests/test_view_browser.py

bench: $(STAMP)
	$(PY) -m bench.shards

clean:
	rm -rf $(VENV) $(DEMO_OUT)
