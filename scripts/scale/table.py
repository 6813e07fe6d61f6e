"""The table of `make bench-scale`: one row per index and setting, from the JSON lines of
both sides (scale_bench and faiss_side.py), grouped by map size."""

import json
import sys

print("| entries | side | index | parameters | build s | memory MiB | queries/s, 1 thread | queries/s, all | top-1 agreement | R@1 at 20 m |")
print("| ---: | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
for line in open(sys.argv[1]):
    if not line.startswith("{"):
        continue
    r = json.loads(line)
    print(f"| {r['entries']:,} | {r['side']} | {r['index']} | {r['params']} | {r['build_s']:.1f} | "
          f"{r['memory_mib']:.0f} | {r['qps_1_thread']:,.0f} | {r['qps_all_threads']:,.0f} | "
          f"{r['top1_agreement']:.4f} | {r['recall1_20m']:.3f} |")
