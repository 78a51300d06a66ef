# Two entry points (README quick start):  make demo   and   make test
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
OUT     ?= out/demo
# The versions the suite was verified with (refresh: see README, "Reliability").
CONSTRAINTS := constraints.txt

.PHONY: setup demo test test-numerics bench fuzz-nightly constraints clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

# torch first, pinned: an unpinned torch would pull a multi-GB CUDA build.
$(VENV)/.installed: pyproject.toml $(CONSTRAINTS) | $(BIN)/python
	bash .ci/install-system-deps.sh
	$(BIN)/pip install -q --upgrade pip -c $(CONSTRAINTS)
	$(BIN)/pip install -q torch==2.13.0 -c $(CONSTRAINTS)
	$(BIN)/pip install -q -e '.[jax,gl,test]' -c $(CONSTRAINTS)
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(BIN)/ssao-torch demo --out $(OUT)

# The whole suite on the machine's best CPU kernels, then the numerically sensitive tests
# (optimisers, compiled vs eager: marker "numerics") again under ATen's avx2 and default kernels.
test: setup
	$(BIN)/python -m pytest -n 2 -q
	$(MAKE) --no-print-directory test-numerics

test-numerics: setup
	ATEN_CPU_CAPABILITY=avx2 $(BIN)/python -m pytest -n 2 -q -m numerics
	ATEN_CPU_CAPABILITY=default $(BIN)/python -m pytest -n 2 -q -m numerics

fuzz-nightly: setup
	HYPOTHESIS_PROFILE=nightly $(BIN)/python -m pytest -q tests/test_fuzz.py

bench: setup
	$(BIN)/python benchmarks/run_all.py

# Re-pin after a deliberate upgrade (see the script's header for the whole procedure).
constraints: | $(BIN)/python
	bash .ci/refresh-constraints.sh $(VENV)

clean:
	rm -rf $(VENV) out runs .cache
