# The two commands of the README, and their helpers. `make run` runs the main job, `make test`
# every test; both install what is missing first (tools/setup.sh).
SHELL := /bin/bash
AGDO_CACHE ?= /var/cache/agdo
export AGDO_CACHE
export LIBTORCH ?= $(AGDO_CACHE)/libtorch
export AGDO_PYTHON ?= $(AGDO_CACHE)/venv/bin/python
CARGO ?= cargo

.PHONY: setup build run test lint
setup:
	@tools/setup.sh

build: setup
	$(CARGO) build --release --bin agdo

run: build
	target/release/agdo demo --out runs/demo

test: setup
	$(CARGO) test --release --workspace
	$(CARGO) test --release -p agdo-robots --features tls --test tls --test roles

lint: setup
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --release --workspace --all-targets -- -D warnings
	$(CARGO) clippy --release -p agdo-robots --features tls --all-targets -- -D warnings
