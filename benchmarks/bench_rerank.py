"""What bev-align re-ranking costs at query time and on disk, beside plain retrieval, in one run.

    python benchmarks/bench_rerank.py [--map 495] [--queries 285] [--channels 32] [--grid 32]
                                      [--dim 2048] [--k 20] [--shift 1] [--repeats 3] [--json]

Writes a map and a query file of random unit descriptors (and random float16 BEV maps of the
`small` preset's shape, C x 32 x 32; the demo city's counts by default) into a temporary folder,
then times `crplace eval`'s code (crplace_cli.evaluate.evaluate_files) on them without re-ranking,
with RCSHR, and with `--rerank bev-align` at K and the shift, alternating the three `--repeats`
times (the machine is shared: the median of each, side by side). Prints seconds per query of each,
the ratio to plain retrieval, and the file sizes with and without the maps.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def write_files(folder: Path, n_map: int, n_q: int, dim: int, channels: int, grid: int, seed: int = 0) -> dict:
    """{"map", "queries", "map_plain"}: descriptor files of random data (maps and RCS histograms in
    the first two; the third the same map without BEV maps, for the size)."""
    from db.index import index_for_build
    from db.rerank import RCS_BINS
    from db.store import DescriptorWriter

    rng = np.random.default_rng(seed)
    out = {}
    for name, n, maps in (("map", n_map, True), ("queries", n_q, True), ("map_plain", n_map, False)):
        d = rng.normal(size=(n, dim)).astype(np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        xy = rng.uniform(0, 2000, size=(n, 2))
        path = folder / f"{name}.h5"
        with DescriptorWriter(path, dim, {"model": "bench", "checkpoint_sha256": "0"}, rcs_bins=RCS_BINS,
                              bev_shape=(channels, grid, grid) if maps else None) as w:
            for lo in range(0, n, 64):
                hi = min(n, lo + 64)
                w.append(d[lo:hi], [f"{name}{i}" for i in range(lo, hi)], xy[lo:hi],
                         rcs_histograms=rng.integers(0, 9, size=(hi - lo, RCS_BINS)).astype(np.float32),
                         bev_maps=rng.normal(size=(hi - lo, channels, grid, grid)).astype(np.float16) if maps else None)
            out[name] = w.finish(before_rename=index_for_build("flat", None))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", type=int, default=495)
    ap.add_argument("--queries", type=int, default=285)
    ap.add_argument("--dim", type=int, default=2048)
    ap.add_argument("--channels", type=int, default=32)
    ap.add_argument("--grid", type=int, default=32)
    ap.add_argument("--k", type=int, default=20)
    ap.add_argument("--shift", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    from crplace_cli.evaluate import evaluate_files

    settings = {"plain": None, "rcshr": ("rcshr", a.k, 0.5), "bev-align": ("bev-align", a.k, a.shift)}
    with tempfile.TemporaryDirectory(prefix="crplace-bench-rerank-") as tmp:
        files = write_files(Path(tmp), a.map, a.queries, a.dim, a.channels, a.grid)
        times = {k: [] for k in settings}
        for _ in range(a.repeats):
            for name, rr in settings.items():
                t0 = time.perf_counter()
                evaluate_files(files["map"], files["queries"], rerank=rr)
                times[name].append(time.perf_counter() - t0)
        sizes = {k: os.path.getsize(v) for k, v in files.items()}
    med = {k: statistics.median(v) for k, v in times.items()}
    res = {"map": a.map, "queries": a.queries, "k": a.k, "shift": a.shift, "maps": [a.channels, a.grid, a.grid],
           "seconds": med, "per_query_ms": {k: 1000 * v / a.queries for k, v in med.items()},
           "ratio_to_plain": {k: v / med["plain"] for k, v in med.items()},
           "map_bytes": sizes["map"], "map_bytes_without_maps": sizes["map_plain"]}
    if a.json:
        print(json.dumps(res))
        return 0
    print(f"{a.map} map entries, {a.queries} queries, {a.dim}-d, BEV maps {a.channels}x{a.grid}x{a.grid} float16; "
          f"K {a.k}, shift {a.shift}; median of {a.repeats}, side by side")
    for k in settings:
        print(f"  {k:10s} eval {med[k]:.3f} s  ({res['per_query_ms'][k]:.2f} ms a query)  {res['ratio_to_plain'][k]:.2f}x plain")
    print(f"  map file {sizes['map'] / 1e6:.1f} MB with BEV maps, {sizes['map_plain'] / 1e6:.1f} MB without "
          f"({sizes['map'] / sizes['map_plain']:.2f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
