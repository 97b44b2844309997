# Two entry points (see README): `make demo` and `make test`. Both set up .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast clean models bench

$(STAMP): pyproject.toml $(wildcard plugins/*/pyproject.toml)
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[test]' $(foreach p,$(wildcard plugins/*/pyproject.toml),-e $(dir $(p)))
	touch $(STAMP)

demo: $(STAMP)
	mkdir -p runs
	$(BIN)/kpam-bt run mug_on_rack --seed 1 --rerun runs/demo.rrd

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

# Every benchmark (README "Measured"), for people rather than CI: the `bench` extra (pydrake, large)
# gets its own stamp so `make test` never pulls it, and `bench solver` then measures Drake too.
BENCH_STAMP := $(VENV)/.installed-bench

$(BENCH_STAMP): $(STAMP)
	$(BIN)/python -m pip install -q -e '.[bench]'
	touch $(BENCH_STAMP)

bench: $(BENCH_STAMP)
	for b in solver ik cell trial perception collision; do $(BIN)/kpam-bt bench $$b || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache

# Every shipped perception model from nothing (about an hour on 2 CPU cores): labelled frames for
# mug and shoe into data/ (gitignored), then the segmenter, the keypoint networks and the mankey
# baselines into kpam_bt/models/ (each .pt with its .json card). MODEL_FRAMES frames per category.
MODEL_FRAMES ?= 3000
MODEL_DATA := data
MODEL_DIR := kpam_bt/models

models: $(STAMP)
	@set -e; start=$$(date +%s); \
	for c in mug shoe; do $(BIN)/kpam-bt data generate $$c --count $(MODEL_FRAMES) --out $(MODEL_DATA)/$$c --workers 2; done; \
	$(BIN)/kpam-bt train segmentation --data $(MODEL_DATA)/mug --data $(MODEL_DATA)/shoe --out $(MODEL_DIR)/segmentation.pt; \
	for c in mug shoe; do \
		$(BIN)/kpam-bt train keypoints --category $$c --data $(MODEL_DATA)/$$c --out $(MODEL_DIR)/keypoints_$$c.pt; \
		$(BIN)/kpam-bt train keypoints --category $$c --head mankey --data $(MODEL_DATA)/$$c --out $(MODEL_DIR)/mankey_$$c.pt; \
	done; \
	echo "make models: $$(( $$(date +%s) - start )) s wall time in all"
