"""How spread out are a descriptor file's descriptors, and how much of them is the DFT's DC term?

    .venv/bin/python benchmarks/descriptor_stats.py map.h5 [more.h5 ...] [--json]

Per file: the share of |d|^2 in the zero-frequency coefficient (only for DFT-head files: the
coefficient at the centre of the crop x crop block, see models/descriptor.py), and the mean and
5th percentile of the pairwise Euclidean distance between the (unit) descriptors. Random unit
vectors in D dimensions are about sqrt(2) = 1.41 apart; a collapsed model's are close to 0.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from db.store import load  # noqa: E402


def stats(path: str, max_rows: int = 2000, seed: int = 0) -> dict:
    ds = load(path, yaw=False)
    d = np.asarray(ds.descriptors, np.float64)
    if len(d) > max_rows:
        d = d[np.random.default_rng(seed).choice(len(d), max_rows, replace=False)]
    cfg = ds.attrs.get("config") or {}
    cfg = json.loads(cfg) if isinstance(cfg, str) else cfg
    out = {"file": path, "n": int(len(d)), "dim": int(d.shape[1])}
    crop = int(round(math.sqrt(d.shape[1])))
    if cfg.get("aggregator", "dft") == "dft" and crop * crop == d.shape[1]:
        dc = (crop // 2) * crop + crop // 2
        out["dc_share"] = float((d[:, dc] ** 2).sum() / max((d ** 2).sum(), 1e-30))
    sq = (d ** 2).sum(1)
    dist = np.sqrt(np.maximum(sq[:, None] + sq[None] - 2 * d @ d.T, 0))
    iu = np.triu_indices(len(d), 1)
    out["mean_pairwise"] = float(dist[iu].mean()) if len(iu[0]) else float("nan")
    out["p05_pairwise"] = float(np.percentile(dist[iu], 5)) if len(iu[0]) else float("nan")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rows = [stats(f) for f in args.files]
    if args.json:
        for r in rows:
            print(json.dumps(r))
        return 0
    print(f"{'file':40s} {'n':>5s} {'dim':>5s} {'DC share':>9s} {'mean dist':>9s} {'p5 dist':>8s}")
    for r in rows:
        dc = f"{r['dc_share']:.3f}" if "dc_share" in r else "n/a"
        print(f"{r['file'][-40:]:40s} {r['n']:5d} {r['dim']:5d} {dc:>9s} {r['mean_pairwise']:9.3f} {r['p05_pairwise']:8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
