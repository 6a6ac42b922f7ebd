# The two commands of the README, and their helpers. `make run` runs the main job, `make test`
# every test; both install what is missing first (tools/setup.sh).
SHELL := /bin/bash
AGDO_CACHE ?= /var/cache/agdo
export AGDO_CACHE
export LIBTORCH ?= $(AGDO_CACHE)/libtorch
export AGDO_PYTHON ?= $(AGDO_CACHE)/venv/bin/python
CARGO ?= cargo

.PHONY: setup build run test test-avx2 lint world-models
setup:
	@tools/setup.sh

build: setup
	$(CARGO) build --release --bin agdo

run: build
	target/release/agdo demo --out runs/demo

# Every part runs even when an earlier one fails; the end names the parts that failed.
test: setup
	@CARGO=$(CARGO) tools/test.sh

# The whole suite as on a CPU with AVX2 only (no AVX-512, no AMX): libtorch and oneDNN capped.
test-avx2: setup
	@CARGO=$(CARGO) tools/test.sh --avx2

lint: setup
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --release --workspace --all-targets -- -D warnings
	$(CARGO) clippy --release -p agdo-robots --features tls --all-targets -- -D warnings

# The learned plugins trained on the simulated cell and compared (tools/world_models.sh): a
# world data set (`agdo synth --world`), then OS-AGDO, its three ablations and OOAL from random
# weights with the scratch recipe (every variable, on the many-shot split), each where
# `agdo bench task --weights` and `agdo eval --weights` find it:
# $(WORLD_MODELS)/<name>/best.safetensors; then `agdo grid` of them all and the heuristic in
# $(WORLD_MODELS)/compare, and with WORLD_BENCH_SEEDS > 0 `agdo bench task` of each.
WORLD_DATA ?= data/world
WORLD_MODELS ?= runs/world-models
WORLD_TRAIN_SEEDS ?= 3
WORLD_TEST_SEEDS ?= 2
WORLD_ITERS ?= 3000
WORLD_JOBS ?= 2
WORLD_BENCH_SEEDS ?= 0
world-models: build
	AGDO=target/release/agdo DATA=$(WORLD_DATA) OUT=$(WORLD_MODELS) TRAIN_SEEDS=$(WORLD_TRAIN_SEEDS) \
	  TEST_SEEDS=$(WORLD_TEST_SEEDS) ITERS=$(WORLD_ITERS) JOBS=$(WORLD_JOBS) BENCH_SEEDS=$(WORLD_BENCH_SEEDS) \
	  tools/world_models.sh
