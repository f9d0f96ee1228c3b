"""Validation curves of training runs side by side, one recipe per group: is a recipe ahead over
seeds, or inside the noise?

    .venv/bin/python benchmarks/compare_runs.py NAME=RUN[,RUN...] NAME2=RUN[,RUN...] ... [--json]

Each argument names the runs (`crplace train ... -o RUN`) of one recipe, one per seed, in the same
seed order in every group. For every epoch that all runs of a group validated (metrics.csv rows
with a val R@1; `--val-initial` is epoch 0) it prints each run's val R@1 / R@5, the training loss
and the group's mean; then, for every later group, the paired differences from the first group
(run i against run i) at the epochs both validated, their mean and how many are ahead. One val
query of the demo city is 1.4 points of R@1 (71 queries): a mean difference of a few points over
three seeds is inside the noise, whatever its sign.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np


def read_run(run: Path) -> dict:
    """{epoch: (val_r1, val_r5, loss)} of the validated epochs of `run/metrics.csv`."""
    path = Path(run) / "metrics.csv"
    if not path.exists():
        raise SystemExit(f"{path}: no metrics.csv (not a crplace train run directory)")
    out = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if row.get("val_r1") not in ("", None):
                loss = float(row["loss"]) if row.get("loss") not in ("", None) else float("nan")
                out[int(row["epoch"])] = (float(row["val_r1"]), float(row["val_r5"]), loss)
    return out


def parse_group(arg: str) -> tuple[str, list[Path]]:
    if "=" not in arg:
        raise SystemExit(f"{arg!r}: expected NAME=RUN[,RUN...]")
    name, runs = arg.split("=", 1)
    return name, [Path(r) for r in runs.split(",") if r]


def compare(groups: dict[str, list[dict]]) -> dict:
    """Per group: the epochs all its runs validated with the mean R@1 / R@5; per later group the
    paired R@1 differences from the first group."""
    out = {"groups": {}, "paired": {}}
    for name, runs in groups.items():
        epochs = sorted(set.intersection(*(set(r) for r in runs))) if runs else []
        out["groups"][name] = {e: {"r1": float(np.mean([r[e][0] for r in runs])),
                                   "r5": float(np.mean([r[e][1] for r in runs]))} for e in epochs}
    first, *later = list(groups)
    base = groups[first]
    for name in later:
        pairs = list(zip(base, groups[name]))   # run i against run i
        diffs = {e: [b[e][0] - a[e][0] for a, b in pairs]
                 for e in sorted(set(out["groups"][first]) & set(out["groups"][name]))}
        flat = [d for v in diffs.values() for d in v]
        out["paired"][name] = {"by_epoch": diffs, "mean": float(np.mean(flat)) if flat else None,
                               "ahead": sum(d > 0 for d in flat), "level": sum(d == 0 for d in flat), "n": len(flat)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("groups", nargs="+", metavar="NAME=RUN[,RUN...]")
    ap.add_argument("--json", action="store_true", help="print the comparison as JSON")
    args = ap.parse_args(argv)
    named = [parse_group(a) for a in args.groups]
    groups = {name: [read_run(r) for r in runs] for name, runs in named}
    res = compare(groups)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    for (name, runs), data in zip(named, groups.values()):
        for run, d in zip(runs, data):
            print(f"{name:>12s} {run.name:<14s} " + "  ".join(f"e{e} {r1:.3f}/{r5:.3f} (loss {ls:.2f})" for e, (r1, r5, ls) in sorted(d.items())))
        print(f"{name:>12s} {'mean':<14s} " + "  ".join(f"e{e} {v['r1']:.3f}/{v['r5']:.3f}" for e, v in res["groups"][name].items()))
    first = named[0][0]
    for name, p in res["paired"].items():
        if p["n"]:
            per = "  ".join(f"e{e} " + " ".join(f"{100 * d:+.1f}" for d in v) for e, v in p["by_epoch"].items())
            print(f"{name} - {first}, val R@1 points by epoch (run by run): {per}; mean {100 * p['mean']:+.1f}, "
                  f"{p['ahead']} of {p['n']} ahead, {p['level']} level")
    return 0


if __name__ == "__main__":
    sys.exit(main())
