"""FAISS index kinds side by side, and build-db's memory as the map grows.

Part 1, for 256-d clustered synthetic descriptors at each N in --sizes: build time, index size,
process memory growth, queries/s, and top-1 agreement with the exact flat index, for flat,
HNSW, IVF-Flat and IVF-PQ (the kinds `build-db --index` offers). Queries are noisy revisits of
database entries, so the nearest neighbour is near (but not at) its cluster and ANN is not trivial.

Part 2: peak RSS of `crplace build-db --from-npz` (a subprocess each) at N and 10 N samples.

    .venv/bin/python benchmarks/bench_index.py                          # N = 1e4, 1e6 (a few minutes)
    .venv/bin/python benchmarks/bench_index.py --sizes 10000,100000 --memory-sizes 2000,20000

Goals (issue 5): at 1e6 an index with >= 99 % top-1 agreement at >= 10x flat's queries/s, and
one under 100 MB; build-db peak memory for 10x the samples grows by < 20 %.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

# OpenMP threads that spin while waiting make FAISS many times slower on a shared, busy CPU.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def clustered(n: int, dim: int, q: int, seed: int = 0):
    """n unit vectors around n/100 centres (spread 0.5 of the centre norm); q noisy revisits."""
    rng = np.random.default_rng(seed)
    k = max(1, n // 100)
    centres = rng.standard_normal((k, dim), dtype=np.float32)
    x = np.empty((n, dim), np.float32)
    step = 1 << 17
    for i in range(0, n, step):
        m = min(step, n - i)
        c = rng.integers(0, k, m)
        x[i:i + m] = centres[c] + 0.5 * rng.standard_normal((m, dim), dtype=np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    pick = rng.choice(n, q, replace=False)
    qs = x[pick] + 0.03 * rng.standard_normal((q, dim), dtype=np.float32)
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    return x, qs.astype(np.float32)


def bench_kinds(n: int, dim: int, nq: int, threads: int, kinds: list[str]):
    from db.index import build_index, index_nbytes, resolve_factory, search, set_threads

    set_threads(threads)
    x, q = clustered(n, dim, nq)
    rows = []
    truth = None
    flat_qps = None
    for kind in kinds:
        fac, params = resolve_factory(kind, n, dim)
        m0 = rss_mb()
        t0 = time.perf_counter()
        index = build_index(x, fac, threads)
        build = time.perf_counter() - t0
        mem = rss_mb() - m0
        size = index_nbytes(index) if fac != "Flat" else x.nbytes
        search(index, q[:10], 1, params)  # warm up
        t0 = time.perf_counter()
        d, i = search(index, q, 1, params)
        dt = time.perf_counter() - t0
        qps = nq / dt
        if truth is None:
            truth = (d[:, 0], i[:, 0])
            flat_qps = qps
        # agreement: same top-1, or an equally distant one (ties)
        agree = float(np.mean((i[:, 0] == truth[1]) | (np.abs(d[:, 0] - truth[0]) <= 1e-6)))
        rows.append((n, fac, params, build, size / 2**20, mem, qps, qps / flat_qps, agree))
        print(f"  N={n:>8} {fac:<16} {str(params):<18} build {build:7.1f} s  size {size / 2**20:8.1f} MB  "
              f"rss +{mem:7.1f} MB  {qps:9.0f} q/s  x{qps / flat_qps:6.1f} flat  top-1 agree {100 * agree:6.2f} %",
              flush=True)
        del index
    return rows


def build_db_peak_mb(n: int, dim: int, tmp: str) -> float:
    """Peak RSS (MB) of one `crplace build-db --from-npz` subprocess on n samples."""
    rng = np.random.default_rng(n)
    npz = os.path.join(tmp, f"d{n}.npz")
    d = rng.standard_normal((n, dim), dtype=np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    np.savez(npz, descriptors=d, poses=rng.uniform(0, 1000, (n, 2)),
             sample_tokens=np.array([f"{i:032x}" for i in range(n)]), timestamps=np.arange(n, dtype=np.int64),
             conditions=np.zeros(n, np.uint8))
    del d
    out = os.path.join(tmp, f"d{n}.h5")
    wrapper = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
               "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(r.returncode)")
    cmd = [sys.executable, "-c", wrapper, sys.executable, "-m", "crplace_cli.cli", "-q", "build-db", "--from-npz", npz, "-o", out]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if res.returncode != 0:
        raise SystemExit(f"build-db failed: {res.stderr.strip()}")
    peak = int(res.stdout.strip().splitlines()[-1]) / 1024
    print(f"  build-db --from-npz N={n:>8}: peak RSS {peak:7.1f} MB, {time.perf_counter() - t0:5.1f} s, "
          f"file {os.path.getsize(out) / 2**20:7.1f} MB", flush=True)
    os.remove(npz)
    os.remove(out)
    return peak


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="10000,1000000")
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--kinds", default="flat;hnsw;ivf-flat;ivfpq",
                    help="';'-separated --index values (flat first); ivf-flat = IVF<sqrt N>,Flat")
    ap.add_argument("--memory-sizes", default="10000,100000", help="N and 10 N for build-db's peak memory ('' to skip)")
    args = ap.parse_args()
    from db.index import _nlist

    kinds = [k for k in args.kinds.split(";") if k]
    print(f"index kinds, {args.dim}-d clustered descriptors, {args.queries} queries, {args.threads} threads, top-1 search")
    allrows = []
    for n in (int(s) for s in args.sizes.split(",") if s):
        ks = [f"IVF{_nlist(n)},Flat" if k == "ivf-flat" else k for k in kinds]
        allrows += bench_kinds(n, args.dim, args.queries, args.threads, ks)
    big = max((r[0] for r in allrows), default=0)
    fast = [r for r in allrows if r[0] == big and r[1] != "Flat" and r[8] >= 0.99 and r[7] >= 10]
    small = [r for r in allrows if r[0] == big and r[4] < 100]
    print(f"goal at N={big}: >= 99 % agreement at >= 10x flat: "
          + (", ".join(f"{r[1]} ({100 * r[8]:.2f} %, x{r[7]:.1f})" for r in fast) or "NOT MET")
          + "; under 100 MB: " + (", ".join(f"{r[1]} ({r[4]:.1f} MB, {100 * r[8]:.1f} %)" for r in small) or "NOT MET"))
    if args.memory_sizes:
        n1, n2 = (int(s) for s in args.memory_sizes.split(","))
        with tempfile.TemporaryDirectory(prefix="crplace-bench-") as tmp:
            p1 = build_db_peak_mb(n1, args.dim, tmp)
            p2 = build_db_peak_mb(n2, args.dim, tmp)
        print(f"build-db peak memory: {p1:.1f} MB at N={n1}, {p2:.1f} MB at N={n2}: "
              f"ratio {p2 / p1:.3f} (goal < 1.20) -> {'met' if p2 / p1 < 1.2 else 'NOT MET'}")


if __name__ == "__main__":
    main()
