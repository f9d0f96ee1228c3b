"""Choose bev-align's K and shift on the validation queries (never the test set).

    python benchmarks/tune_rerank.py RUN/best.pt CACHE [RUN2/best.pt CACHE2 ...] [--workdir DIR]
                                     [--k 5,10,20] [--shift 0,1,2,3] [--set val] [--threads N] [--json]

For each checkpoint / cache pair: encodes the cache's database and --set samples with the
checkpoint and their radar BEV maps (`build-db --bev-maps`; into --workdir/N, reused there when
made from the same checkpoint, else a temporary folder), then scores the --set queries (`crplace
eval`'s code) without re-ranking and with `--rerank bev-align` at every K x shift. It prints each
run's R@1 and their mean; the pick is the best mean R@1, ties to the smaller K, then the smaller
shift, so one setting serves every run (no per-run tuning). On 71 val queries one query is 1.4
points: a single run's best setting is noise-prone (issue 9, findings 71 and 79), the reason for
several runs. db/rerank.py's BEV_ALIGN_K / BEV_ALIGN_SHIFT are its pick over four runs: the
tables' budget of crplace at training seeds 0, 1, 2 on the demo city and at seed 1 on the seed-1
city (README, "Results on the synthetic city").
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


def pick(results: list[dict]) -> tuple[int, int]:
    """The (K, shift) of the best mean R@1 over the runs' sweeps; ties to the smaller K, then the
    smaller shift."""
    keys = [k for k in results[0] if k != "none"]
    return min(keys, key=lambda ks: (-sum(r[ks]["1"] for r in results) / len(results), ks[0], ks[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="CHECKPOINT CACHE", help="One or more checkpoint / cache pairs.")
    ap.add_argument("--workdir", default=None, help="Keep the encoded files here, one folder per pair (reused when "
                                                     "from the same checkpoint).")
    ap.add_argument("--set", dest="set_name", default="val", help="Query set to tune on (default val; never test).")
    ap.add_argument("--k", default="5,10,20")
    ap.add_argument("--shift", default="0,1,2,3")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.set_name == "test":
        ap.error("tune on the validation set; the test set never steers a choice")
    if len(a.runs) % 2:
        ap.error("give CHECKPOINT CACHE pairs")
    try:
        ks, shifts = _ints(a.k), _ints(a.shift)
    except ValueError:
        ap.error("--k and --shift take comma-separated whole numbers")
    if not ks or not shifts or min(ks) < 1 or min(shifts) < 0:
        ap.error("--k needs values >= 1 and --shift values >= 0")
    pairs = list(zip(a.runs[::2], a.runs[1::2]))
    results, counts = [], []
    with tempfile.TemporaryDirectory(prefix="crplace-tune-") as tmp:
        from db.store import describe

        for i, (ckpt, cache) in enumerate(pairs):
            work = Path(a.workdir or tmp) / str(i)
            work.mkdir(parents=True, exist_ok=True)
            map_h5 = encoded(cache, ckpt, "database", work / "map.h5", a.threads)
            q_h5 = encoded(cache, ckpt, a.set_name, work / f"{a.set_name}.h5", a.threads)
            results.append(sweep(map_h5, q_h5, ks, shifts))
            counts.append(describe(q_h5, verify=False)["samples"])
    best = pick(results)
    keys = [k for k in results[0] if k != "none"]
    if a.json:
        print(json.dumps({"set": a.set_name, "pick": {"k": best[0], "shift": best[1]},
                          "runs": [{"checkpoint": os.path.abspath(c), "cache": os.path.abspath(d), "queries": n,
                                    "none": r["none"], "grid": [{"k": k, "shift": s, "recall": r[(k, s)]} for k, s in keys]}
                                   for (c, d), n, r in zip(pairs, counts, results)]}))
        return 0
    for i, ((ckpt, cache), n) in enumerate(zip(pairs, counts)):
        print(f"run {i}: {ckpt} on {cache}, {a.set_name}: {n} queries (one query = {100 / max(n, 1):.1f} points)")
    head = "".join(f"  run {i:<4d}" for i in range(len(pairs)))
    print(f"  R@1 [%]               {head}   mean")

    def line(label, key):
        vals = [100 * r[key]["1"] for r in results]
        cells = "".join(f"  {v:8.1f}" for v in vals)
        return f"  {label:22s}{cells}  {sum(vals) / len(vals):6.1f}"

    print(line("no re-ranking", "none"))
    for k, s in keys:
        print(line(f"bev-align K {k:2d} shift {s}", (k, s)) + ("  <- pick" if (k, s) == best else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
