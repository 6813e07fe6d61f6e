#!/usr/bin/env python3
"""Check-time measurement (NumPy; not part of the build or the tests): an ensemble of
several runs of scripts/generalise.sh, each run's normalised embeddings concatenated (so
the similarity is the mean of the runs' cosine similarities), scored as the runs are:
R@1 at 20 m on the ground plane, averaged over the two held-out towns, in the order
paper 2D->3D, paper 3D->2D, cross-drive 2D->3D, cross-drive 3D->2D.

  python3 scripts/ensemble_check.py work/generalise/avg15-s1 work/generalise/avg15-s2

With one run it repeats that run's own figures (a check of this script)."""
import json
import struct
import sys

import numpy as np

PAPER = ["30:30", "31:31"]
CROSS = ["40:30", "41:31"]


def load(path):
    """(embeddings [N, D], positions [N, 3]) of a liploc.embeddings safetensors file."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()

    def tensor(key, dtype):
        a, b = header[key]["data_offsets"]
        return np.frombuffer(data[a:b], dtype=dtype).reshape(header[key]["shape"])

    if header["__metadata__"].get("format") != "liploc.embeddings":
        sys.exit(f"{path}: not a liploc.embeddings file")
    return tensor("embeddings", np.float32), tensor("position", np.float64)


def recall1(runs, query, database, query_modality, database_modality):
    def joined(sequence, modality):
        parts = [load(f"{r}/emb/{sequence}.{modality}.emb.safetensors") for r in runs]
        unit = [e / np.linalg.norm(e, axis=1, keepdims=True) for e, _ in parts]
        return np.concatenate(unit, axis=1), parts[0][1]

    q, qpos = joined(query, query_modality)
    d, dpos = joined(database, database_modality)
    best = (q @ d.T).argmax(axis=1)
    # Ground plane of the synthetic world's KITTI-360 layout: x and y.
    dist = np.hypot(qpos[:, 0] - dpos[best, 0], qpos[:, 1] - dpos[best, 1])
    return float((dist <= 20.0).mean())


def main():
    runs = sys.argv[1:]
    if not runs:
        sys.exit(__doc__)
    cols = []
    for pairs in (PAPER, CROSS):
        for qm, dm in (("camera", "lidar"), ("lidar", "camera")):
            cols.append(np.mean([recall1(runs, *p.split(":"), qm, dm) for p in pairs]))
    print(" / ".join(f"{c:.3f}" for c in cols), " ".join(runs))


if __name__ == "__main__":
    main()
