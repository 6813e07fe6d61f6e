"""The training-step table of `make bench-vs-torch`: liploc's `cargo bench -p liploc-train
--bench train_step` output and PyTorch's `bench_step.py` output (run one after the other
on the same machine) side by side, with the ratio liploc / PyTorch per config. Where the
outputs hold several rounds (the halves alternating), each side's figure is its fastest
round. Each config's FLOPs are PyTorch's count of its step (FlopCounterMode), and each
side's share of the machine's limit is FLOPs / step time / the sgemm peak liploc's bench
measured in the same run. The last line reads `worst liploc/PyTorch ratio: X.XX` for
scripts.
Usage: speed_table.py LIPLOC_OUTPUT TORCH_OUTPUT"""
import re
import sys

STEP = re.compile(r"^(cpu|burn|pytorch)\s+(\S+)\s+camera \[(\d+), (\d+)\] lidar \[(\d+), (\d+)\] batch\s+(\d+):\s+([\d.]+) s/step")
FLOPS = re.compile(r"^flops\s+(\S+)\s+camera \[(\d+), (\d+)\] lidar \[(\d+), (\d+)\] batch\s+(\d+):\s+([\d.]+) GFLOP/step")
PEAK = re.compile(r"^sgemm peak: ([\d.]+) GFLOP/s")


def flops_and_peak(path):
    """The step GFLOP per config (PyTorch's count) and the best sgemm peak (liploc's run)."""
    flops, peak = {}, None
    for line in open(path):
        line = line.strip()
        m = FLOPS.match(line)
        if m:
            arch, ch, cw, lh, lw, batch, gflop = m.groups()
            flops[(arch, f"{cw}x{ch} + {lw}x{lh}", int(batch))] = float(gflop)
        m = PEAK.match(line)
        if m:
            peak = max(peak or 0.0, float(m.group(1)))
    return flops, peak


def steps(path):
    found, rounds, other = {}, {}, []
    for line in open(path):
        m = STEP.match(line.strip())
        if m:
            who, arch, ch, cw, lh, lw, batch, sec = m.groups()
            key = (arch, f"{cw}x{ch} + {lw}x{lh}", int(batch))
            found[(who, key)] = min(float(sec), found.get((who, key), float("inf")))
            rounds[(who, key)] = rounds.get((who, key), 0) + 1
        elif line.startswith(("data loader", "torch ", "threads", "cpu:", "sgemm peak")):
            # The first round's line of each kind.
            if not any(o.split(":")[0] == line.strip().split(":")[0] for o in other):
                other.append(line.strip())
    return found, max(rounds.values(), default=0), other


ours, rounds, ours_other = steps(sys.argv[1])
theirs, _, theirs_other = steps(sys.argv[2])
flops, _ = flops_and_peak(sys.argv[2])
_, peak = flops_and_peak(sys.argv[1])
print("| config | liploc (s/step) | PyTorch (s/step) | liploc / PyTorch | without fused kernels (s/step) "
      "| step GFLOP (PyTorch's count) | liploc % of sgemm peak | PyTorch % |")
print("| --- | --- | --- | --- | --- | --- | --- | --- |")
worst = 0.0
for (who, key), sec in ours.items():
    if who != "cpu":
        continue
    arch, sizes, batch = key
    ref = theirs.get(("pytorch", key))
    unfused = ours.get(("burn", key))
    ratio = sec / ref if ref else None
    if ratio is not None:
        worst = max(worst, ratio)
    print(f"| {arch}, {sizes}, batch {batch} | {sec:.3f} | {ref:.3f} | {ratio:.2f} |"
          if ref else f"| {arch}, {sizes}, batch {batch} | {sec:.3f} | - | - |", end="")
    print(f" {unfused:.3f} |" if unfused else " - |", end="")
    gflop = flops.get(key)
    if gflop and peak:
        share = lambda t: f"{100 * gflop / t / peak:.0f}" if t else "-"
        print(f" {gflop:.2f} | {share(sec)} | {share(ref)} |")
    else:
        print(" - | - | - |")
for line in ours_other + theirs_other:
    print(f"\n{line}", end="")
print()
if rounds > 1:
    print(f"rounds: {rounds}, liploc and PyTorch alternating; each figure the fastest round's median step")
print(f"worst liploc/PyTorch ratio: {worst:.2f}")
