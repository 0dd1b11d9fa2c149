# The two commands of the README. Each creates .venv on a fresh machine and installs pinned versions.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test demo test-slow clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	# torch is pinned on the same pip line as everything else, so no CUDA build is pulled in.
	# The optional extras (parquet, minari, gym) too, so the test-suite checks those formats end to end.
	# --no-compile, then compileall on every core: pip writes the bytecode of ~2 GB of packages on one core
	# (54 s of a 116 s install, measured); the parallel pass writes the same .pyc files. A file written for a
	# newer Python (torch ships a 3.12-only test helper) does not compile and is skipped, as pip skips it, so
	# compileall's exit status is not checked.
	$(BIN)/python -m pip install -q --no-compile -c constraints.txt torch==2.13.0 -e '.[dev,all]'
	$(BIN)/python -m compileall -q -j 0 $$($(BIN)/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])') > /dev/null 2>&1 || true
	touch $(STAMP)

# The tests run in $(WORKERS) pytest-xdist processes (the CI machine has 2 cores; each process runs torch on
# one thread, tests/conftest.py). --dist loadfile keeps each test file in one process, so a module's
# fixtures (a collected dataset, a trained model) are built once. WORKERS=0 runs them in this process.
WORKERS ?= 2

test: $(STAMP)
	$(BIN)/ruff check src tests
	$(BIN)/mypy
	MUJOCO_GL=disable $(BIN)/python -m pytest -q -n $(WORKERS) --dist loadfile --no-loadscope-reorder

test-slow: $(STAMP)
	MUJOCO_GL=disable $(BIN)/python -m pytest -q -m slow

demo: $(STAMP)
	MUJOCO_GL=disable $(BIN)/tdflow demo

clean:
	rm -rf $(VENV) build src/*.egg-info
