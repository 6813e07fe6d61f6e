"""The training-step table of `make bench-vs-torch`: liploc's `cargo bench -p liploc-train
--bench train_step` output and PyTorch's `bench_step.py` output (run one after the other
on the same machine) side by side, with the ratio liploc / PyTorch per config, then the
inference table (both encoders and heads forward, liploc's CPU inference backend against
torch.no_grad()). Where the outputs hold several rounds (the halves alternating), each
side's figure is its fastest round.

FLOPs: liploc counts its fused kernels' products as it runs a step (`counted` lines),
and a ViT's bench says what its last block leaves out (`skipped`: only the class token
leaves the encoder, so that block computes the other tokens' keys and values alone);
PyTorch's FlopCounterMode counts its own (`flops` lines), which include recomputing the
attention scores in the backward (liploc keeps them from the forward). The table gives
both, checks that liploc's count with what it skipped and PyTorch's without the
recompute agree within 2 %, and gives each side's share of the machine's limit as the
model's work (liploc's count with what it skipped) / step time / the sgemm peak
liploc's bench measured just before that config's steps (the same work for both sides;
the machine's speed drifts within minutes). The
table also pairs the two sides round by round (a minute apart) and gives the median of
those ratios per config. The last line reads `worst liploc/PyTorch ratio: X.XX` (of the
fastest rounds) for scripts.
Usage: speed_table.py LIPLOC_OUTPUT TORCH_OUTPUT"""
import re
import sys

CONFIG = r"(\S+)\s+camera \[(\d+), (\d+)\] lidar \[(\d+), (\d+)\] batch\s+(\d+):\s+"
STEP = re.compile(r"^(cpu|burn|pytorch)\s+" + CONFIG + r"([\d.]+) s/step")
INFER = re.compile(r"^(infer|pytorch-infer)\s+" + CONFIG + r"([\d.]+) s/batch")
FLOPS = re.compile(r"^(flops|counted|skipped)\s+" + CONFIG + r"([\d.]+) GFLOP/step(?:, ([\d.]+) of them recomputing)?")
AGREE = 0.02
PEAK = re.compile(r"^sgemm peak: ([\d.]+) GFLOP/s")
CONFIG_PEAK = re.compile(r"^peak\s+" + CONFIG + r"([\d.]+) GFLOP/s")


def key_of(arch, ch, cw, lh, lw, batch):
    return (arch, f"{cw}x{ch} + {lw}x{lh}", int(batch))


def flops_and_peak(path):
    """The step GFLOP per (counter, config) -- `flops` PyTorch's count less its recompute,
    `counted` liploc's, `skipped` what liploc left out -- the recompute apart, and the best sgemm peak in the file: overall
    (key None) and per config (measured just before its steps)."""
    flops, recompute, peak = {}, {}, {}
    for line in open(path):
        line = line.strip()
        m = FLOPS.match(line)
        if m:
            who, *config, gflop, again = m.groups()
            key = key_of(*config)
            if who == "skipped":
                flops[(who, key)] = float(gflop)
                continue
            recompute[key] = float(again or 0.0)
            flops[(who, key)] = float(gflop) - recompute[key]
        m = PEAK.match(line)
        if m:
            peak[None] = max(peak.get(None, 0.0), float(m.group(1)))
        m = CONFIG_PEAK.match(line)
        if m:
            *config, gflops = m.groups()
            key = key_of(*config)
            peak[key] = max(peak.get(key, 0.0), float(gflops))
    return flops, recompute, peak


def timings(path, pattern):
    """Every round's figure per (side, config), in order, the fastest round's, the number
    of rounds, and the context lines."""
    each, other = {}, []
    for line in open(path):
        m = pattern.match(line.strip())
        if m:
            who, *config, sec = m.groups()
            each.setdefault((who, key_of(*config)), []).append(float(sec))
        elif line.startswith(("data loader", "torch ", "threads", "cpu:", "sgemm peak")):
            # The first round's line of each kind.
            if not any(o.split(":")[0] == line.strip().split(":")[0] for o in other):
                other.append(line.strip())
    fastest = {key: min(secs) for key, secs in each.items()}
    return each, fastest, max(map(len, each.values()), default=0), other


ours_each, ours, rounds, ours_other = timings(sys.argv[1], STEP)
theirs_each, theirs, _, theirs_other = timings(sys.argv[2], STEP)
counted, _, peak = flops_and_peak(sys.argv[1])
torch_flops, recompute, _ = flops_and_peak(sys.argv[2])
print("| config | liploc (s/step) | PyTorch (s/step) | liploc / PyTorch | without fused kernels (s/step) "
      "| step GFLOP (liploc's count + what it skips) | PyTorch's count (+ its recompute) | sgemm peak (GFLOP/s) "
      "| liploc % of sgemm peak | PyTorch % | liploc / PyTorch per round (the two a minute apart) |")
print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
worst, worst_median, disagree = 0.0, 0.0, []
for (who, key), sec in ours.items():
    if who != "cpu":
        continue
    arch, sizes, batch = key
    ref = theirs.get(("pytorch", key))
    unfused = ours.get(("burn", key))
    ratio = sec / ref if ref else None
    if ratio is not None:
        worst = max(worst, ratio)
    cells = [f"{arch}, {sizes}, batch {batch}", f"{sec:.3f}", f"{ref:.3f}" if ref else "-",
             f"{ratio:.2f}" if ratio else "-", f"{unfused:.3f}" if unfused else "-"]
    ours_g, theirs_g = counted.get(("counted", key)), torch_flops.get(("flops", key))
    skipped = counted.get(("skipped", key), 0.0)
    cells.append((f"{ours_g:.2f} + {skipped:.2f}" if skipped else f"{ours_g:.2f}") if ours_g else "-")
    # The model's work: what liploc computed and what its shortcut made unnecessary.
    ours_g = ours_g + skipped if ours_g else ours_g
    cells.append(f"{theirs_g:.2f} (+ {recompute[key]:.2f})" if theirs_g is not None else "-")
    if ours_g and theirs_g and abs(ours_g - theirs_g) > AGREE * theirs_g:
        disagree.append(f"{arch}: {ours_g:.2f} against {theirs_g:.2f}")
    limit = peak.get(key, peak.get(None))
    share = lambda t: f"{100 * ours_g / t / limit:.0f}" if t and ours_g and limit else "-"
    cells += [f"{limit:.0f}" if limit else "-", share(sec), share(ref)]
    # Round by round: the same rounds of both files, in order.
    paired = [a / b for a, b in zip(ours_each[(who, key)], theirs_each.get(("pytorch", key), []))]
    if paired:
        ranked, mid = sorted(paired), len(paired) // 2
        median = ranked[mid] if len(paired) % 2 else (ranked[mid - 1] + ranked[mid]) / 2
        worst_median = max(worst_median, median)
        cells.append(", ".join(f"{r:.2f}" for r in paired) + f" (median {median:.2f})")
    else:
        cells.append("-")
    print("| " + " | ".join(cells) + " |")
for line in ours_other + theirs_other:
    print(f"\n{line}", end="")
print()
if rounds > 1:
    print(f"rounds: {rounds}, liploc and PyTorch alternating; each figure the fastest round's median step")
if disagree:
    print(f"FLOP counts apart by more than {100 * AGREE:.0f} %: " + "; ".join(disagree))
else:
    print(f"FLOP counts: liploc's (with what it skips) and PyTorch's (less its recompute) within {100 * AGREE:.0f} % on every config")

_, ours_inf, _, _ = timings(sys.argv[1], INFER)
_, theirs_inf, _, _ = timings(sys.argv[2], INFER)
if ours_inf:
    print()
    print("| inference (both encoders and heads, a frame = an image and a scan) "
          "| liploc (frames/s) | PyTorch no_grad (frames/s) | liploc / PyTorch (time) |")
    print("| --- | --- | --- | --- |")
    for (who, key), sec in ours_inf.items():
        arch, sizes, batch = key
        ref = theirs_inf.get(("pytorch-infer", key))
        print(f"| {arch}, {sizes}, batch {batch} | {batch / sec:.1f} | "
              + (f"{batch / ref:.1f} | {sec / ref:.2f} |" if ref else "- | - |"))
print(f"worst median of the per-round ratios: {worst_median:.2f}")
print(f"worst liploc/PyTorch ratio: {worst:.2f}")
