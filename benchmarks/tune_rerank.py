"""Choose bev-align's K and shift on the validation queries (never the test set).

    python benchmarks/tune_rerank.py RUN/best.pt CACHE [--workdir DIR] [--k 5,10,20] [--shift 0,1,2,3]
                                     [--set val] [--threads N] [--json]

Encodes CACHE's database and --set samples with the checkpoint and their radar BEV maps
(`build-db --bev-maps`; into --workdir, reused there when made from the same checkpoint, else a
temporary folder), then scores the --set queries (`crplace eval`'s code) without re-ranking and
with `--rerank bev-align` at every K x shift, and prints R@1 / R@5 of each beside the plain
descriptor's. The pick is the best R@1, ties to the smaller K, then the smaller shift. db/rerank.py's
BEV_ALIGN_K / BEV_ALIGN_SHIFT are this script's pick for the whole-frame tables' crplace on the demo
city (issue 9, finding 71); on 71 val queries one query is 1.4 points, so close settings are level.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def encoded(cache: str, checkpoint: str, set_name: str, out: Path, threads: int | None) -> str:
    """`out`, a descriptor file of `set_name` with BEV maps, made unless it is already there from
    the same checkpoint."""
    from crplace_cli.encode import encode_cache, file_sha256
    from db.store import describe

    if out.exists():
        d = describe(out, verify=False)
        if d.get("checkpoint_sha256") == file_sha256(checkpoint) and d.get("bev_maps"):
            return str(out)
        out.unlink()
    return encode_cache(cache, str(out), checkpoint, set_name, device="cpu", threads=threads, bev_maps=True)


def sweep(map_h5: str, q_h5: str, ks: list[int], shifts: list[int]) -> dict:
    """{"none": recall, (K, s): recall} with recall = {"1": .., "5": ..} over the queries of q_h5."""
    from crplace_cli.evaluate import evaluate_files

    def recall(rerank):
        return evaluate_files(map_h5, q_h5, recall_ns=(1, 5), rerank=rerank)["recall"]

    out = {"none": recall(None)}
    for k in ks:
        for s in shifts:
            out[(k, s)] = recall(("bev-align", k, s))
    return out


def pick(results: dict) -> tuple[int, int]:
    """The (K, shift) of the best R@1; ties to the smaller K, then the smaller shift."""
    keys = [k for k in results if k != "none"]
    return min(keys, key=lambda ks: (-results[ks]["1"], ks[0], ks[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("cache")
    ap.add_argument("--workdir", default=None, help="Keep the encoded files here (reused when from the same checkpoint).")
    ap.add_argument("--set", dest="set_name", default="val", help="Query set to tune on (default val; never test).")
    ap.add_argument("--k", default="5,10,20")
    ap.add_argument("--shift", default="0,1,2,3")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.set_name == "test":
        ap.error("tune on the validation set; the test set never steers a choice")
    with tempfile.TemporaryDirectory(prefix="crplace-tune-") as tmp:
        work = Path(a.workdir or tmp)
        work.mkdir(parents=True, exist_ok=True)
        map_h5 = encoded(a.cache, a.checkpoint, "database", work / "map.h5", a.threads)
        q_h5 = encoded(a.cache, a.checkpoint, a.set_name, work / f"{a.set_name}.h5", a.threads)
        res = sweep(map_h5, q_h5, _ints(a.k), _ints(a.shift))
        from db.store import describe

        n = describe(q_h5, verify=False)["samples"]
    best = pick(res)
    if a.json:
        print(json.dumps({"checkpoint": os.path.abspath(a.checkpoint), "set": a.set_name, "queries": n,
                          "none": res["none"], "pick": {"k": best[0], "shift": best[1]},
                          "grid": [{"k": k, "shift": s, "recall": r} for (k, s), r in
                                   ((key, v) for key, v in res.items() if key != "none")]}))
        return 0
    print(f"{a.checkpoint} on {a.cache}, {a.set_name}: {n} queries (one query = {100 / max(n, 1):.1f} points)")
    print(f"  no re-ranking          R@1 {100 * res['none']['1']:.1f}  R@5 {100 * res['none']['5']:.1f}")
    for (k, s), r in ((key, v) for key, v in res.items() if key != "none"):
        mark = "  <- pick" if (k, s) == best else ""
        print(f"  bev-align K {k:2d} shift {s}  R@1 {100 * r['1']:.1f}  R@5 {100 * r['5']:.1f}{mark}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
