# ncactl: `make test` and `make reproduce [SCALE=smoke|full]` set everything up on a fresh machine.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
NCACTL := $(VENV)/bin/ncactl
SCALE  ?= full
# a smoke run writes results-smoke/ so it never replaces full-scale run folders
RESULTS ?= $(if $(filter smoke,$(SCALE)),results-smoke,results)
WORKERS ?= 2
# the report goes where `ncactl report` puts it: <results>/report at scale full,
# <results>/scales/<scale>/report at any other (ncactl/store.py, Store.report_folder)
STAMP  := $(VENV)/.installed
# PORTABLE=1: MKL and oneDNN run their AVX2 code paths (ncactl/machine.py PORTABLE_KERNELS), which
# gave the same bytes with ATen's AVX2 and AVX-512 kernels: reproducible on any x86-64 CPU with
# AVX2, at ~1.1-1.2x the CPU time (README, reproducibility). Recorded in every manifest.
ifeq ($(PORTABLE),1)
export MKL_CBWR := AVX2
export ONEDNN_MAX_CPU_ISA := AVX2
endif
SMOKE_ISING := --size 16 --equilibration 200 --record 200 --replicas 4 --temperatures 1.9,2.1,2.27,2.5,3.0

.PHONY: install test lint reproduce plan report bench cross-cpu ising smoke clean

$(PY):
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)

# torch first and pinned: an unpinned torch pulls a multi-GB CUDA build.
$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev,ray]'
	touch $(STAMP)

install: $(STAMP)

# the suite in TEST_WORKERS processes (pytest-xdist), one torch thread each: the tests are single-threaded,
# so two cores run it in about half the time (TEST_WORKERS=0: in this process, as plain pytest does)
TEST_WORKERS ?= 2
test: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest $(if $(filter-out 0,$(TEST_WORKERS)),-n $(TEST_WORKERS) --dist worksteal) tests

lint: $(STAMP)
	$(VENV)/bin/ruff check ncactl tests benchmarks
	$(VENV)/bin/lint-imports

# Every experiment of experiments.yaml (in its order) at SCALE, the Ising figure, then the report. Resumable: finished
# jobs are skipped, so rerunning after an interruption loses only the jobs in flight.
# A finished Ising scan (<results>/ising/scan.parquet) is kept; `make ising` reruns it.
reproduce: $(STAMP)
	test -f $(RESULTS)/ising/scan.parquet || $(NCACTL) criticality ising --results $(RESULTS) $(if $(filter smoke,$(SCALE)),$(SMOKE_ISING))
	for e in $$($(PY) -c "from ncactl.specs import load_experiments; print(*load_experiments('experiments.yaml').names)"); do \
	  $(NCACTL) train $$e --scale $(SCALE) --results $(RESULTS) --workers $(WORKERS) --no-mlflow || status=1; \
	done; \
	$(NCACTL) report --results $(RESULTS) --scale $(SCALE) $(README_CLAIMS); exit $${status:-0}

# what `make reproduce` would run, copy or skip, per experiment and variant, with its cost estimated from
# stored runs (the --dry-run of every experiment in one call, so shared trainings count once); nothing runs
plan: $(STAMP)
	$(PY) -m ncactl.commands.plan --scale $(SCALE) --results $(RESULTS) --workers $(WORKERS)

ising: $(STAMP)
	$(NCACTL) criticality ising --results $(RESULTS) $(if $(filter smoke,$(SCALE)),$(SMOKE_ISING))

# at scale full into results/, the README's claims table follows the report's
README_CLAIMS = $(if $(and $(filter full,$(SCALE)),$(filter results,$(RESULTS))),--readme README.md)
report: $(STAMP)
	$(NCACTL) report --results $(RESULTS) --scale $(SCALE) $(README_CLAIMS)

bench: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m benchmarks.run
	$(PY) -m benchmarks.readme

# do forced CPU kernels change a short training's bytes, at what cost? (README, reproducibility)
cross-cpu: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m benchmarks.cross_cpu

clean:
	rm -rf $(VENV) .pytest_cache
