"""The table of `make bench-scale`: one row per map, index and setting, from the JSON lines
of both sides (scale_bench and faiss_side.py). "build + search s" is the build and the
search of all 10 000 queries on all threads; "estimated" is the top-1 agreement an index
that chose its own setting estimated of itself when built."""

import json
import sys

print("| map | entries | side | index | parameters | build s | build + search s | memory MiB | queries/s, 1 thread | queries/s, all | top-1 agreement | estimated | R@1 at 20 m |")
print("| --- | ---: | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
for line in open(sys.argv[1]):
    if not line.startswith("{"):
        continue
    r = json.loads(line)
    total = r["build_s"] + r["queries"] / r["qps_all_threads"]
    estimated = r.get("estimated_top1")
    estimated = "" if estimated is None else f"{estimated:.4f}"
    print(f"| {r['map']} | {r['entries']:,} | {r['side']} | {r['index']} | {r['params']} | {r['build_s']:.1f} | "
          f"{total:.1f} | {r['memory_mib']:.0f} | {r['qps_1_thread']:,.0f} | {r['qps_all_threads']:,.0f} | "
          f"{r['top1_agreement']:.4f} | {estimated} | {r['recall1_20m']:.3f} |")
