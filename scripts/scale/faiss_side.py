"""The faiss side of `make bench-scale` (faiss is a check-time reference, never a
dependency): IndexFlatIP, IndexHNSWFlat (M 16, efConstruction 100) at several efSearch,
and IndexIVFFlat at liploc's nlist and probe counts, over the map scale_world wrote.
One JSON line per index and setting, the same fields as the liploc side; agreement is
counted against liploc's exact top-1 (exact_top1.npy)."""

import json
import sys
import time

import faiss
import numpy as np

K = 20


def main(directory, nlist):
    db = np.ascontiguousarray(np.load(f"{directory}/database.npy"))
    q = np.ascontiguousarray(np.load(f"{directory}/queries.npy"))
    db_xy = np.load(f"{directory}/database_xy.npy")
    q_xy = np.load(f"{directory}/queries_xy.npy")
    exact_top1 = np.load(f"{directory}/exact_top1.npy")
    faiss.normalize_L2(db)
    faiss.normalize_L2(q)
    threads = faiss.omp_get_max_threads()
    one_thread_slice = q[: max(len(q) // 10, 1)]

    def rate(index, queries, n_threads):
        faiss.omp_set_num_threads(n_threads)
        t = time.perf_counter()
        _, found = index.search(queries, K)
        seconds = time.perf_counter() - t
        faiss.omp_set_num_threads(threads)
        return len(queries) / seconds, found

    def report(name, params, build_s, index, slice_for_one=None):
        qps, found = rate(index, q, threads)
        qps1, _ = rate(index, q if slice_for_one is None else slice_for_one, 1)
        top1 = found[:, 0]
        near = np.linalg.norm(db_xy[np.maximum(top1, 0)] - q_xy, axis=1) <= 20.0
        print(json.dumps({
            "side": "faiss " + faiss.__version__, "map": directory.rstrip("/").split("/")[-1].split("-")[0],
            "entries": len(db), "queries": len(q), "index": name, "params": params,
            "build_s": build_s,
            "memory_mib": faiss.serialize_index(index).nbytes / 2**20,
            "qps_1_thread": qps1, "qps_all_threads": qps,
            "top1_agreement": float(np.mean(top1 == exact_top1)),
            "recall1_20m": float(np.mean(near & (top1 >= 0))),
        }), flush=True)

    dim = db.shape[1]
    flat = faiss.IndexFlatIP(dim)
    t = time.perf_counter()
    flat.add(db)
    report("IndexFlatIP", "", time.perf_counter() - t, flat, one_thread_slice)
    del flat

    hnsw = faiss.IndexHNSWFlat(dim, 16, faiss.METRIC_INNER_PRODUCT)
    hnsw.hnsw.efConstruction = 100
    t = time.perf_counter()
    hnsw.add(db)
    build = time.perf_counter() - t
    for ef in (64, 128, 256, 512):
        hnsw.hnsw.efSearch = ef
        report("IndexHNSWFlat", f"M 16, efConstruction 100, efSearch {ef}", build, hnsw)
    del hnsw

    quantizer = faiss.IndexFlatIP(dim)
    ivf = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_INNER_PRODUCT)
    t = time.perf_counter()
    ivf.train(db)
    ivf.add(db)
    build = time.perf_counter() - t
    for nprobe in (32, 64, 128, 256):
        ivf.nprobe = nprobe
        report("IndexIVFFlat", f"nlist {nlist}, nprobe {nprobe}", build, ivf)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
