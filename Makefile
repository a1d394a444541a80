# Fresh machine: `make demo` (install + closed-loop planner demo), `make test` (install + lint + tests).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
EXTRAS := train,sim,planner,plots,av2,womd,ray,dev

.PHONY: install demo test lint pytest clean-venv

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

pytest: $(STAMP)
	$(PY) -m pytest

test: lint pytest

clean-venv:
	rm -rf $(VENV)
