# Fresh machine: `make demo` (install + closed-loop planner demo), `make test` (install + lint + tests).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
EXTRAS := train,sim,planner,plots,av2,womd,ray,dev

.PHONY: install demo test lint pytest test-runtime clean-venv

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# the CPU build of torch; an unpinned torch would pull a multi-GB CUDA build
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[$(EXTRAS)]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m planner_demo --demo --strategy mi --budget 4 --frames out/demo_frames.png --json out/demo.json

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m mypy cbp_prio export planner_demo

# Both cores (pytest-xdist, one test file per worker so module fixtures are built once); one thread per
# worker so torch and onnxruntime do not oversubscribe them; the 15 slowest tests are printed at the end.
TEST_WORKERS ?= 2
pytest: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile --durations=15

# Torch-free job: its own venv with only the runtime dependencies (numpy, onnxruntime) + pytest + hypothesis;
# the package is installed NON-editable and the `runtime`-marked tests run from a copy of tests/ (so the
# installed package, not the source tree, is imported). conftest refuses the run if torch is importable.
RVENV ?= .venv-runtime
RPY := $(abspath $(RVENV))/bin/python
RSTAMP := $(RVENV)/.installed-stamp
RUNTIME_WORK := out/test-runtime
RUNTIME_TESTS := tests/test_runtime.py tests/test_selection.py tests/test_manifest.py tests/test_geometry.py tests/test_io_utils.py \
	tests/test_scene.py tests/test_features.py tests/bench/test_fuzz.py tests/sources/test_loading.py tests/sources/test_shards.py

$(RSTAMP): pyproject.toml
	python3 -m venv $(RVENV)
	$(RPY) -m pip install --quiet --upgrade pip
	$(RPY) -m pip install --quiet "setuptools>=77" wheel "pytest>=8" "hypothesis>=6.100" .
	touch $(RSTAMP)

test-runtime: $(RSTAMP)
	$(RPY) -m pip install --quiet --no-deps --no-build-isolation --force-reinstall .
	rm -rf $(RUNTIME_WORK) && mkdir -p $(RUNTIME_WORK)
	cp -r tests pyproject.toml $(RUNTIME_WORK)/
	cd $(RUNTIME_WORK) && CBP_PRIO_RUNTIME_ONLY=1 OMP_NUM_THREADS=1 $(RPY) -m pytest -p no:cacheprovider -m runtime $(RUNTIME_TESTS)

# The three jobs run side by side (pytest's export leaves CPU idle that lint and the torch-free job use);
# each job's output is printed whole when it ends.
test:
	$(MAKE) --no-print-directory -j3 --output-sync=target lint pytest test-runtime

clean-venv:
	rm -rf $(VENV) $(RVENV)
