# scp: make targets mirror the pipeline stages; each one sets up the environment first.
#   make demo   calibrate -> sweep -> identify -> solve -> validate -> describe -> reach (sim rig)
#   make test   the test suite
# Variables: OUT (artefact folder), RIG, PLAN, KIND, BASIS, SEED, TARGET, N_TARGETS, N_REACH,
#   WORKERS (test processes: auto = one per core, 0 = serial).
#   make adapt  space-filling start, then rounds of plan --from / sweep / identify (scripts/adapt.sh):
#   ADAPT_OUT, N0, N_ROUND, ROUNDS, CV_MM (stop at this CV median), BUDGET_H (rig hours), REPEATS.

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
SCP    := $(BIN)/scp
OUT    ?= out/demo
RIG    ?= configs/rigs/sim.yaml
PLAN   ?= configs/sweeps/demo.yaml
BASIS  ?= auto
KIND   ?= auto
SEED   ?= 1
TARGET ?= 120,-30,55
N_TARGETS ?= 40
N_REACH ?= 5
WORKERS ?= auto
ADAPT_OUT ?= out/adapt
N0     ?= 100
N_ROUND ?= 50
ROUNDS ?= 4
CV_MM  ?= 2
BUDGET_H ?= 3
REPEATS ?= 3

.PHONY: setup demo test test-fast bench lint calibrate sweep identify solve validate reach adapt clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# a plain path entry (compat) starts faster than the import-hook editable install
	$(BIN)/python -m pip install --quiet -e '.[dev,bench]' --config-settings editable_mode=compat \
		|| $(BIN)/python -m pip install --quiet -e '.[dev,bench]'
	touch $@

setup: $(VENV)/.installed

$(OUT):
	mkdir -p $(OUT)

$(OUT)/calibration.yaml: $(RIG) | setup $(OUT)
	$(SCP) calibrate --rig $(RIG) --seed $(SEED) -o $@

# an interrupted sweep leaves its journal: the next `make sweep` resumes it. The dataset and
# its transients are one grouped target (made together; either missing reruns the sweep)
$(OUT)/dataset.parquet $(OUT)/transients.parquet &: $(OUT)/calibration.yaml $(PLAN) $(RIG)
	$(SCP) sweep --rig $(RIG) --calibration $(OUT)/calibration.yaml --plan $(PLAN) \
		--seed $(SEED) --transients $(OUT)/transients.parquet -o $(OUT)/dataset.parquet \
		$$(test -d $(OUT)/dataset.parquet.journal && echo --resume)

$(OUT)/model.yaml: $(OUT)/dataset.parquet $(OUT)/transients.parquet
	$(SCP) identify $(OUT)/dataset.parquet --kind $(KIND) $(if $(filter basis,$(KIND)),--basis $(BASIS)) \
		--transients $(OUT)/transients.parquet --report $(OUT)/fit.png -o $@

$(OUT)/solution.yaml: $(OUT)/model.yaml
	$(SCP) solve --model $(OUT)/model.yaml --target $(TARGET) -o $@

$(OUT)/validation.parquet: $(OUT)/model.yaml $(OUT)/calibration.yaml
	$(SCP) validate --rig $(RIG) --calibration $(OUT)/calibration.yaml \
		--model $(OUT)/model.yaml --random $(N_TARGETS) --seed $(SEED) -o $@

# closed loop after the open loop: a few targets corrected from the tracker (docs/reach.md)
$(OUT)/reach.parquet: $(OUT)/model.yaml $(OUT)/calibration.yaml
	$(SCP) reach --rig $(RIG) --calibration $(OUT)/calibration.yaml \
		--model $(OUT)/model.yaml --random $(N_REACH) --seed $(SEED) -o $@

calibrate: $(OUT)/calibration.yaml
sweep: $(OUT)/dataset.parquet
identify: $(OUT)/model.yaml
solve: $(OUT)/solution.yaml
validate: $(OUT)/validation.parquet
reach: $(OUT)/reach.parquet

# the summary comes from the artefacts, so it is printed even when nothing had to be rebuilt
demo: setup
	$(MAKE) --no-print-directory solve validate OUT=$(OUT)
	@$(SCP) describe $(OUT)/validation.parquet
	$(MAKE) --no-print-directory reach OUT=$(OUT)
	@echo "open loop, expect the validation table's RMS (random targets on the rig), not identify's cross-validated figure (the plan's own configurations)"
	@echo "artefacts in $(OUT)/ (fit: $(OUT)/fit.png, validation: $(OUT)/validation.png, closed loop: $(OUT)/reach.png)"

# learn with the fewest rig hours: scp plan --space-filling, then rounds of scp plan --from /
# scp sweep / scp identify (all datasets) until CV_MM, BUDGET_H or ROUNDS (README)
adapt: setup
	SCP=$(SCP) PY=$(BIN)/python OUT=$(ADAPT_OUT) RIG=$(RIG) KIND=$(KIND) SEED=$(SEED) \
		N0=$(N0) N=$(N_ROUND) ROUNDS=$(ROUNDS) CV_MM=$(CV_MM) BUDGET_H=$(BUDGET_H) \
		REPEATS=$(REPEATS) bash scripts/adapt.sh

# the suite on one pytest-xdist worker per core (WORKERS=0: in this process, serially); tests
# sharing a module-scoped fixture stay on one worker (tests/conftest.py)
test: setup
	$(BIN)/python -m pytest -n $(WORKERS) --dist loadgroup

test-fast: setup
	$(BIN)/python -m pytest -n $(WORKERS) --dist loadgroup -m "not slow"

bench: setup
	for b in benchmarks/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

lint: setup
	$(BIN)/ruff check .

clean:
	rm -rf out
