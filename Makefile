# The two commands of the README, and their helpers. `make run` runs the main job, `make test`
# every test; both install what is missing first (tools/setup.sh).
SHELL := /bin/bash
AGDO_CACHE ?= /var/cache/agdo
export AGDO_CACHE
export LIBTORCH ?= $(AGDO_CACHE)/libtorch
export AGDO_PYTHON ?= $(AGDO_CACHE)/venv/bin/python
CARGO ?= cargo

.PHONY: setup build run test test-avx2 lint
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
