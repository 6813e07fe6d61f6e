#!/usr/bin/env python3
"""The tables of docs/results/generalisation.md from scripts/generalise.sh's results.jsonl:
one row per run name and epoch count (levers, and each lever's curve), R@1 at 20 m averaged over the held-out towns, each protocol
and direction, mean over seeds with the seeds' spread, chance beside, training seconds.

  python3 scripts/generalise_table.py work/generalise/results.jsonl [NAME ...]

Only the standard library is used."""
import json
import sys
from collections import OrderedDict


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    runs = OrderedDict()
    for line in open(sys.argv[1]):
        if line.strip():
            r = json.loads(line)
            key = f"{r['name']} ({r['epochs']} ep)"
            runs.setdefault(key, {})[r["seed"]] = r  # a rerun of a seed replaces it
    names = sys.argv[2:] or list(runs)
    cols = [("paper", "2D->3D"), ("paper", "3D->2D"), ("cross", "2D->3D"), ("cross", "3D->2D")]
    print("| run | flags | seeds | train s | paper 2D->3D R@1 | paper 3D->2D R@1 | cross-drive 2D->3D R@1 | cross-drive 3D->2D R@1 | chance R@1 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in names:
        seeds = runs.get(name)
        if not seeds:
            continue
        cells, chance = [], []
        for proto, direction in cols:
            per_seed = []
            for r in seeds.values():
                vals = [p["r1"] for p in r["pairs"] if p["direction"] == direction
                        and (p["query"] == p["database"]) == (proto == "paper")]
                chance += [p["chance_r1"] for p in r["pairs"] if p["direction"] == direction]
                per_seed.append(sum(vals) / len(vals))
            mean = sum(per_seed) / len(per_seed)
            spread = f" ({min(per_seed):.3f}-{max(per_seed):.3f})" if len(per_seed) > 1 else ""
            cells.append(f"{mean:.3f}{spread}")
        secs = sum(r["train_s"] for r in seeds.values()) / len(seeds)
        flags = next(iter(seeds.values()))["flags"] or "-"
        print(f"| {name} | `{flags}` | {','.join(str(s) for s in seeds)} | {secs:.0f} | " + " | ".join(cells)
              + f" | {sum(chance) / len(chance):.3f} |")


if __name__ == "__main__":
    main()
