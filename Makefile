# liploc: build, test, benchmark, the CPU demo, and the paper's tables from data-manifests/.
#
#   make demo                     synthetic town -> recall table (README: its time on a 2-core machine)
#   make test                     what CI runs
#   make table-exp_large KITTI_ROOT=/data/kitti
#   make tables-synthetic         every synthetic manifest, one combined table
#   make torch-parity PYTHON=...  numeric parity with PyTorch + timm (a Python with torch)
#   make bench-vs-torch PYTHON=...  the training step and inference side by side with PyTorch, with ratios
#   make gpu-carry                CUDA builds of liploc-train and its step bench + a frames file, in target/gpu-carry (scripts/gpu/check.sh runs them)
#   make memory                   peak memory of the streaming stages against input size -> docs/results/memory.md
#   make bench-scale PYTHON=...   search at 200 000 and 1 000 000 entries (two map kinds) beside faiss -> $(WORK)/scale/table.md
#   make build | bench | check-manifests | fmt | clippy | clean
#   make help                     this list
#   make faults                   SIGKILL and SIGTERM every stage 20 times each, bad-input catalogue -> docs/results/reliability.md
#   make memory-rosbag            peak memory of liploc-preprocess --dataset rosbag on 0.2 and 2 GiB bags -> docs/results/memory.md
#   make adapt-generalise         liploc-train --from on the generalisation benchmark's held-out towns -> docs/results/adaptation.md's table rows
#
# Intermediate files live under $(WORK)/<experiment>/<stage>; targets are files, so a
# second run redoes only what changed.

CARGO ?= cargo
WORK ?= work
BIN ?= target/release
PYTHON ?= python3
BINARIES := $(addprefix $(BIN)/,liploc-synth liploc-preprocess liploc-train liploc-export liploc-embed liploc-retrieve liploc-evaluate liploc-localize liploc-faults)
SYNTHETIC := $(basename $(notdir $(wildcard data-manifests/synth_*.json)))

.PHONY: help test bench build fmt clippy clean demo adapt-generalise tables-synthetic check-manifests torch-parity bench-vs-torch gpu-carry faults memory memory-rosbag bench-scale

# The list at the top of this file.
help:
	@sed -n '2,/^#$$/p' Makefile | sed 's/^# \{0,1\}//' | sed '/^$$/d'

# Cargo knows which sources changed, so every target that needs the binaries asks it
# (phony: make's own timestamps would miss a source change and run stale binaries).
build:
	$(CARGO) build --release --workspace --bins

# The manifests' generated rules name the binaries as (order-only) prerequisites.
$(BINARIES): build ;

test:
	$(CARGO) test --workspace

bench:
	$(CARGO) bench --workspace

fmt:
	$(CARGO) fmt --all -- --check

clippy:
	$(CARGO) clippy --workspace --all-targets -- -D warnings

# Fault injection with the release binaries (the short variant runs in `make test`).
KILLS ?= 20
# Search at city scale (PYTHON: a Python with faiss-cpu and numpy, a check-time reference
# only): for each of SCALE_SIZES and SCALE_KINDS (low: a map as low-dimensional as a
# trained one; high: one spread over every dimension), a generated map
# (docs/results/scale.md says how) and 10 000 queries; liploc's exact search and IVF index
# (its own estimate of its agreement beside the measured one) beside faiss's IndexFlatIP,
# IndexHNSWFlat and IndexIVFFlat, in one run; then liploc-localize on a map of the largest
# size (start-up, latency, memory: the demo's run, as `make memory`); the tables go to
# $(WORK)/scale/table.md.
SCALE_SIZES ?= 200000 1000000
SCALE_KINDS ?= low high
SCALE := $(WORK)/scale
bench-scale:
	$(CARGO) build --release -p liploc-search --examples
	mkdir -p $(SCALE)
	@echo "# $$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), family $$(grep -m1 'cpu family' /proc/cpuinfo | cut -d: -f2 | xargs), $$(nproc) threads; commit $$(git rev-parse --short HEAD)" > $(SCALE)/results.jsonl
	for n in $(SCALE_SIZES); do for kind in $(SCALE_KINDS); do \
	  target/release/examples/scale_world $$n 10000 1 $(SCALE)/$$kind-$$n --kind $$kind && \
	  target/release/examples/scale_bench $(SCALE)/$$kind-$$n >> $(SCALE)/results.jsonl && \
	  $(PYTHON) scripts/scale/faiss_side.py $(SCALE)/$$kind-$$n $$(python3 -c "print(round(4 * $$n ** 0.5))") >> $(SCALE)/results.jsonl || exit 1; \
	  rm -f $(SCALE)/$$kind-$$n/database.npy; \
	done; done
	(head -1 $(SCALE)/results.jsonl; echo; python3 scripts/scale/table.py $(SCALE)/results.jsonl) > $(SCALE)/table.md
	$(CARGO) build --release -p liploc-measure -p liploc-localize --bins
	(echo; $(BIN)/liploc-memory --bin $(BIN) --frames $(MEMORY_FRAMES) --checkpoint $(MEMORY_RUN) \
	  --large-map $(lastword $(SCALE_SIZES)) --work $(SCALE)/localize) >> $(SCALE)/table.md
	cat $(SCALE)/table.md

# Adaptation to the mapped area (docs/results/adaptation.md): the 8-town base run of the
# generalisation benchmark (the unseen recipe, 20 epochs, seed 1; its frames come from
# `make table-synth_generalise`), then liploc-train --from on each held-out town's earlier
# drive, scored on its later drive and at the other town.
GEN_FRAMES ?= $(WORK)/synth_generalise/frames
GEN_WORLDS := $(foreach t,0 1 2 3 4 5 6 7,--shared-world 1$(t),2$(t))
adapt-generalise: build
	AUGMENT= EPOCHS=20 FRAMES=$(GEN_FRAMES) OUT=$(WORK)/generalise BIN=$(BIN) \
	  bash scripts/generalise.sh unseen 1 --recipe unseen $(GEN_WORLDS)
	for t in "30 40 31 41" "31 41 30 40"; do set -- $$t; \
	  ELSEWHERE=$(GEN_FRAMES)/$$3.mcap:$(GEN_FRAMES)/$$4.mcap BIN=$(BIN) bash scripts/adapt.sh \
	    town-$$1 $(WORK)/generalise/unseen-s1/run $(GEN_FRAMES)/$$1.mcap $(GEN_FRAMES)/$$2.mcap $(WORK)/adapt-generalise; \
	done

faults:
	$(CARGO) build --release --workspace --bins
	rm -rf $(WORK)/faults
	$(BIN)/liploc-faults --bin $(BIN) --work $(WORK)/faults --kills $(KILLS) \
	  --machine "$$(nproc) cores, $$(free -g | awk '/Mem:/{print $$2}') GiB, $$(uname -m), $$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs) (family $$(grep -m1 'cpu family' /proc/cpuinfo | cut -d: -f2 | xargs)), commit $$(git rev-parse --short HEAD 2>/dev/null || echo unknown)" \
	  --report docs/results/reliability.md

# Peak memory of the streaming stages on inputs of 1k, 10k and 50k frames (the demo's
# frames repeated, and a synthetic KITTI odometry drive of 100 frames repeated for
# liploc-preprocess; run `make demo` first, or set MEMORY_FRAMES and MEMORY_RUN).
MEMORY_FRAMES ?= $(WORK)/demo/frames-1.mcap
MEMORY_RUN ?= $(WORK)/demo/run
MEMORY_SIZES ?= 1000,10000,50000
memory:
	$(CARGO) build --release --workspace --bins
	$(BIN)/liploc-synth --out $(WORK)/memory-kitti --layout kitti --sequences 00 --frames 100 -q
	$(BIN)/liploc-memory --bin $(BIN) --frames $(MEMORY_FRAMES) --checkpoint $(MEMORY_RUN) \
	  --kitti-root $(WORK)/memory-kitti --kitti-sequence 00 --sizes $(MEMORY_SIZES) --work $(WORK)/memory

# liploc-preprocess --dataset rosbag on synthetic ROS 2 bags of about 0.2 and 2 GiB.
memory-rosbag:
	$(CARGO) build --release -p liploc-measure -p liploc-synth -p liploc-preprocess --bins
	$(BIN)/liploc-memory --bin $(BIN) --bag-frames 90,900 --work $(WORK)/memory-rosbag

check-manifests:
	$(PYTHON) scripts/manifest.py check data-manifests/*.json

# Numeric parity with PyTorch + timm (needs torch, timm and safetensors in $(PYTHON)):
# timm .pth checkpoints into our backbones, a release-layout best.pth into our model,
# and our exports back into PyTorch with strict loading; one full training step against
# PyTorch's (loss and every updated parameter).
torch-parity:
	$(CARGO) build --release -p liploc-model --example torch_parity --features torch-parity
	$(CARGO) build --release -p liploc-train --example step_parity --features torch-parity
	$(PYTHON) scripts/torch-parity/check.py target/release/examples/torch_parity $(WORK)/torch-parity \
	  target/release/examples/step_parity

# The training step of liploc and of PyTorch + timm, one after the other on this machine
# with as many threads each (PYTHON: a Python with torch and timm; QUICK=1: the small
# configs only), then the table with ratios; its last line reads
# `worst liploc/PyTorch ratio: X.XX`. "without fused kernels" is burn's own modules, in
# the same run. The data loader's figure comes from a small synthetic frames file.
BENCH_VS_TORCH := $(WORK)/bench-vs-torch
# Rounds of the two sides, alternating config by config (burn's unfused modules in the
# first round only): on a shared (virtual) machine the speed drifts by a third within
# minutes, so the two sides of a ratio are measured a minute apart, not a whole bench
# apart, and each side's figure is its fastest round.
BENCH_ROUNDS ?= 2
# BENCH_BASELINE=path: the train-step bench binary of earlier code (`cargo bench -p
# liploc-train --bench train_step --no-run` there, the executable it names, copied), run
# beside the other two in every round: the change as ratios measured in the same minutes.
BENCH_BASELINE ?=
BENCH_ARCHS := resnet_micro resnet_nano vit_micro vit_nano $(if $(QUICK),,vit_small_patch16_224 resnet50)
bench-vs-torch: build
	mkdir -p $(BENCH_VS_TORCH)
	[ -f $(BENCH_VS_TORCH)/frames.mcap ] || { $(BIN)/liploc-synth --out $(BENCH_VS_TORCH)/synth --layout kitti360 \
	  --sequences 0 --frame-count 300 -q && $(BIN)/liploc-preprocess --dataset kitti360 --root $(BENCH_VS_TORCH)/synth \
	  --sequence 0 --camera-size 160x64 --out $(BENCH_VS_TORCH)/frames.mcap -q && rm -rf $(BENCH_VS_TORCH)/synth; }
	rm -f $(BENCH_VS_TORCH)/liploc.txt $(BENCH_VS_TORCH)/pytorch.txt $(BENCH_VS_TORCH)/baseline*
	# The data loader alone first (no architecture is called `none`).
	LIPLOC_BENCH_ONLY=none LIPLOC_BENCH_FRAMES=$(abspath $(BENCH_VS_TORCH)/frames.mcap) \
	  $(CARGO) bench -p liploc-train --bench train_step >> $(BENCH_VS_TORCH)/liploc.txt
	for round in $$(seq $(BENCH_ROUNDS)); do for arch in $(BENCH_ARCHS); do \
	  env $$([ $$round = 1 ] && echo LIPLOC_BENCH_UNFUSED=1) LIPLOC_BENCH_ONLY=$$arch \
	    $(CARGO) bench -p liploc-train --bench train_step >> $(BENCH_VS_TORCH)/liploc.txt \
	    || { cat $(BENCH_VS_TORCH)/liploc.txt; exit 1; }; \
	  LIPLOC_BENCH_ONLY=$$arch $(PYTHON) scripts/torch-parity/bench_step.py $$(nproc) >> $(BENCH_VS_TORCH)/pytorch.txt \
	    || { cat $(BENCH_VS_TORCH)/pytorch.txt; exit 1; }; \
	  if [ -n "$(BENCH_BASELINE)" ]; then LIPLOC_BENCH_ONLY=$$arch $(BENCH_BASELINE) --bench >> $(BENCH_VS_TORCH)/baseline.txt \
	    || { cat $(BENCH_VS_TORCH)/baseline.txt; exit 1; }; fi; \
	done; done
	cat $(BENCH_VS_TORCH)/liploc.txt $(BENCH_VS_TORCH)/pytorch.txt
	@echo
	@$(PYTHON) scripts/torch-parity/speed_table.py $(BENCH_VS_TORCH)/liploc.txt $(BENCH_VS_TORCH)/pytorch.txt \
	  > $(BENCH_VS_TORCH)/table.md
	@cat $(BENCH_VS_TORCH)/table.md
	@if [ -n "$(BENCH_BASELINE)" ]; then echo; echo "baseline ($(BENCH_BASELINE)) against the same PyTorch rounds:"; \
	  $(PYTHON) scripts/torch-parity/speed_table.py $(BENCH_VS_TORCH)/baseline.txt $(BENCH_VS_TORCH)/pytorch.txt \
	  > $(BENCH_VS_TORCH)/baseline-table.md; cat $(BENCH_VS_TORCH)/baseline-table.md; fi

# The demo prints the build time and the pipeline time separately.
demo:
	@start=$$(date +%s); $(CARGO) build --release --workspace --bins; \
	echo "build time: $$(( $$(date +%s) - start )) s"
	WORK=$(WORK) BIN=$(BIN) bash scripts/demo.sh

# What scripts/gpu/check.sh needs on a GPU machine without a toolchain: stripped CUDA
# builds of liploc-train and the train-step bench (xz), and a 600-frame synthetic frames
# file; about 40 MiB in all.
GPU_CARRY := target/gpu-carry
gpu-carry: build
	CUDARC_CUDA_VERSION=13000 CARGO_PROFILE_RELEASE_DEBUG=false CARGO_PROFILE_RELEASE_STRIP=true \
	  $(CARGO) build --release -p liploc-train --features cuda --bins --benches --target-dir target/cuda-strip
	@mkdir -p $(GPU_CARRY)
	xz -6 -T2 -c target/cuda-strip/release/liploc-train > $(GPU_CARRY)/liploc-train.xz
	xz -6 -T2 -c $$(ls -t target/cuda-strip/release/deps/train_step-* | grep -v '\.d$$' | head -1) > $(GPU_CARRY)/train_step.xz
	[ -f $(GPU_CARRY)/frames.mcap ] || { $(BIN)/liploc-synth --out $(GPU_CARRY)/synth --layout kitti360 \
	  --sequences 0 --frame-count 600 --town 7 && $(BIN)/liploc-preprocess --dataset kitti360 \
	  --root $(GPU_CARRY)/synth --sequence 0 --camera-size 160x64 --out $(GPU_CARRY)/frames.mcap && rm -rf $(GPU_CARRY)/synth; }
	@du -sh $(GPU_CARRY)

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
