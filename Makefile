# liploc: build, test, benchmark, the CPU demo, and the paper's tables from data-manifests/.
#
#   make demo                     synthetic town -> recall table (2 cores, about 20 minutes with the build)
#   make test                     what CI runs
#   make table-exp_large KITTI_ROOT=/data/kitti
#   make tables-synthetic         every synthetic manifest, one combined table
#
# Intermediate files live under $(WORK)/<experiment>/<stage>; targets are files, so a
# second run redoes only what changed.

CARGO ?= cargo
WORK ?= work
BIN ?= target/release
PYTHON ?= python3
BINARIES := $(addprefix $(BIN)/,liploc-synth liploc-preprocess liploc-train liploc-embed liploc-retrieve liploc-evaluate)
SYNTHETIC := $(basename $(notdir $(wildcard data-manifests/synth_*.json)))

.PHONY: test bench build fmt clippy clean demo tables-synthetic check-manifests

build: $(BINARIES)

$(BINARIES) &:
	$(CARGO) build --release --workspace --bins

test:
	$(CARGO) test --workspace

bench:
	$(CARGO) bench --workspace

fmt:
	$(CARGO) fmt --all -- --check

clippy:
	$(CARGO) clippy --workspace --all-targets -- -D warnings

check-manifests:
	$(PYTHON) scripts/manifest.py check data-manifests/*.json

# The demo prints the build time and the pipeline time separately.
demo:
	@start=$$(date +%s); $(CARGO) build --release --workspace --bins; \
	echo "build time: $$(( $$(date +%s) - start )) s"
	WORK=$(WORK) BIN=$(BIN) bash scripts/demo.sh

# One generated Makefile fragment per experiment, with real file targets.
$(WORK)/mk/%.mk: data-manifests/%.json scripts/manifest.py
	@mkdir -p $(dir $@)
	$(PYTHON) scripts/manifest.py mk $< --work $(WORK) --bin $(BIN) > $@.tmp && mv $@.tmp $@

TABLE_GOALS := $(patsubst table-%,%,$(filter table-%,$(MAKECMDGOALS)))
ifneq ($(filter tables-synthetic,$(MAKECMDGOALS)),)
TABLE_GOALS += $(SYNTHETIC)
endif
ifneq ($(strip $(TABLE_GOALS)),)
include $(patsubst %,$(WORK)/mk/%.mk,$(sort $(TABLE_GOALS)))
endif

table-%: $(WORK)/%/table.md
	@cat $<

tables-synthetic: $(patsubst %,$(WORK)/%/table.md,$(SYNTHETIC))
	$(BIN)/liploc-evaluate table $(foreach e,$(SYNTHETIC),$(REPORTS_$(e))) --out $(WORK)/tables-synthetic.md
	@cat $(WORK)/tables-synthetic.md

clean:
	rm -rf $(WORK)
	$(CARGO) clean
