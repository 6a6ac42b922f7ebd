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

# The learned plugins trained on the simulated cell: a world data set (`agdo synth --world`),
# then OS-AGDO and OOAL from random weights with the scratch recipe (every variable, on the
# many-shot split), each where `agdo bench task --weights` and `agdo eval --weights` find it:
# $(WORLD_MODELS)/<plugin>/best.safetensors.
WORLD_DATA ?= data/world
WORLD_MODELS ?= runs/world-models
WORLD_TRAIN_SEEDS ?= 3
WORLD_TEST_SEEDS ?= 2
WORLD_ITERS ?= 3000
world-models: build
	target/release/agdo synth --world --out $(WORLD_DATA) --train-seeds $(WORLD_TRAIN_SEEDS) --test-seeds $(WORLD_TEST_SEEDS) --jobs 2
	for m in os-agdo ooal; do \
	  target/release/agdo train --plugin $$m --init random:tiny --recipe scratch --data $(WORLD_DATA) \
	    --out $(WORLD_MODELS)/$$m --iters $(WORLD_ITERS) --eval-every 1000 || exit 1; \
	done
