"""What a CRPlace-family model's BEV maps hold, read spatially: fixed pattern, where they vary, how
sharp they are, and how much place information an alignment would recover.

    python benchmarks/bev_structure.py (RUN/epochN.pt | untrained [--set KEY=VALUE]) CACHE [--queries val]
                                       [--max-shift 2] [--band 4] [--json]

For the camera BEV, the radar BEV (models that read radar) and the BEV the head reads (after fusion
and the BEV encoder), over the database samples of CACHE:
  constant   share of the maps' energy that is the same in every sample (the mean map's): a fixed
             pattern (e.g. the LSS sum splat's frustum-density fan) that tells no place apart;
  radius     where the maps vary between samples: the share of the summed per-cell variance in
             rings of --band cells around the ego (0-4, 4-8, ... cells);
  self-cos   mean cosine of each sample's map (database mean removed) with itself shifted by 1 / 2 / 4
             cells along x: near 1 for smooth maps, near 0 for sharp ones;
and the R@1 of the --queries set (nearest database map, hit within 9 m) with the maps flattened
(shift 0, as camera_path_recall.py) and with matching that tolerates a translation: the best cosine
over query shifts of up to s cells in x and y (the overlap only), s = 1 .. --max-shift, and "+flip"
also over the 180-degree turn. A BEV whose R@1 rises with s holds place information that a
descriptor without translation tolerance does not get (issue 9, finding 64: a trained crplace's
radar BEV .41 flattened, .56 aligned to one cell).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from camera_path_recall import add_arguments, bev_maps, describe, forward_stages, open_inputs  # noqa: E402

SELF_SHIFTS = (1, 2, 4)


def constant_share(maps: np.ndarray) -> float:
    """||mean map||^2 / mean ||map||^2 over maps [S, C, G, G]: 1 when every map is the same."""
    m = maps.reshape(len(maps), -1).astype(np.float64)
    return float((m.mean(0) ** 2).sum() / max((m ** 2).sum(1).mean(), 1e-30))


def radius_shares(maps: np.ndarray, band: int) -> list[float]:
    """Share of the per-cell variance across samples (summed over channels) in rings of `band`
    cells around the grid centre, innermost first, up to the grid's corner."""
    var = maps.astype(np.float64).var(0).sum(0)                           # [G, G]
    g = var.shape[-1]
    c = np.arange(g) - (g - 1) / 2
    r = np.hypot(c[:, None], c[None, :])
    ring = (r // band).astype(int)
    total = max(var.sum(), 1e-30)
    return [float(var[ring == k].sum() / total) for k in range(int(ring.max()) + 1)]


def _unit_rows(x: np.ndarray) -> np.ndarray:
    x = x.reshape(len(x), -1).astype(np.float32)
    x = x - x.mean(1, keepdims=True)
    return x / (np.linalg.norm(x, axis=1, keepdims=True) + 1e-6)


def self_shift_cosine(maps: np.ndarray, shift: int) -> float:
    """Mean cosine of each map (the maps' mean removed) with itself shifted by `shift` cells in x."""
    d = maps - maps.mean(0, keepdims=True)
    a, b = d[..., shift:].reshape(len(d), -1), d[..., :-shift].reshape(len(d), -1)
    return float(((a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-12)).mean())


def shift_tolerant_nearest(q: np.ndarray, db: np.ndarray, max_shift: int, flip: bool = False) -> np.ndarray:
    """Index of each query map's best database map [Q], the best cosine over query shifts of up
    to `max_shift` cells in x and y, each comparing the database maps' central part (a margin of
    `max_shift` cells cut off) with the query's part shifted by (dy, dx); `flip` also tries the
    query turned by 180 degrees. max_shift 0 without flip = flattened nearest neighbour."""
    s, g = max_shift, q.shape[-1]
    ref = _unit_rows(db[..., s:g - s, s:g - s])
    best = np.full((len(q), len(db)), -np.inf, np.float32)
    for qq in (q, q[..., ::-1, ::-1]) if flip else (q,):
        for dy in range(-s, s + 1):
            for dx in range(-s, s + 1):
                part = _unit_rows(qq[..., s + dy:g - s + dy, s + dx:g - s + dx])
                np.maximum(best, part @ ref.T, out=best)
    return best.argmax(1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(ap)
    ap.add_argument("--max-shift", type=int, default=2, help="largest query shift tried, in cells (default 2)")
    ap.add_argument("--band", type=int, default=4, help="ring width of the variance profile, in cells (default 4)")
    a = ap.parse_args(argv)
    if a.max_shift < 0 or a.band < 1:
        sys.exit("bev_structure.py: --max-shift must be >= 0 and --band >= 1")
    from crplace_cli.baselines import hits_at

    net, cache = open_inputs(a)

    def maps(net, batch):
        return {k: v.numpy() for k, v in bev_maps(*forward_stages(net, batch)).items()}

    db_tok, q_tok = cache.tokens("database"), cache.tokens(a.query_set)
    db, q = describe(net, cache, db_tok, maps, a.batch), describe(net, cache, q_tok, maps, a.batch)
    db_xy, q_xy = cache.meta(db_tok)["xy"], cache.meta(q_tok)["xy"]
    out = {}
    for k in db:
        if a.max_shift * 2 >= db[k].shape[-1]:
            sys.exit(f"bev_structure.py: --max-shift {a.max_shift} leaves nothing of a {db[k].shape[-1]}-cell grid")
        r1 = {}
        for s in range(a.max_shift + 1):
            for flip in (False, True):
                match = shift_tolerant_nearest(q[k], db[k], s, flip)
                r1[f"{s}{'+flip' if flip else ''}"] = float(hits_at(match, q_xy, db_xy).mean())
        out[k] = {"grid": int(db[k].shape[-1]), "constant": constant_share(db[k]), "radius": radius_shares(db[k], a.band),
                  "self_cos": {str(s): self_shift_cosine(db[k], s) for s in SELF_SHIFTS}, "r1_by_shift": r1}
    if a.json:
        print(json.dumps({"checkpoint": a.checkpoint, "set": a.query_set, "queries": len(q_tok), "database": len(db_tok),
                          "band": a.band, "bev": out}))
        return 0
    print(f"{a.checkpoint} on {a.cache}: {len(db_tok)} database maps, {a.query_set} R@1 over {len(q_tok)} queries")
    for k, v in out.items():
        rings = " ".join(f"{x:.2f}" for x in v["radius"])
        print(f"{k} ({v['grid']}x{v['grid']} cells): constant {v['constant']:.2f} | variance by {a.band}-cell ring {rings} | "
              f"self-cos at {'/'.join(map(str, SELF_SHIFTS))} cells " + "/".join(f"{x:.2f}" for x in v["self_cos"].values()))
        print("    R@1 by shift " + "  ".join(f"{s} {r:.3f}" for s, r in v["r1_by_shift"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
