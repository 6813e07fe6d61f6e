# liploc: build, test, benchmark. See README.md.
CARGO ?= cargo

.PHONY: test bench build fmt clippy clean

build:
	$(CARGO) build --release --workspace

test:
	$(CARGO) test --workspace

bench:
	$(CARGO) bench --workspace

fmt:
	$(CARGO) fmt --all -- --check

clippy:
	$(CARGO) clippy --workspace --all-targets -- -D warnings

clean:
	$(CARGO) clean
