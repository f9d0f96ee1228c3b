"""How much of an untrained network's recall do BatchNorm's running statistics alone take away?

    .venv/bin/python benchmarks/bn_statistics.py CACHE --model vdisco [--layers all|backbone|rest] [--threads 1] [--json]

A freshly built network (seed 0, preset small) in eval mode normalises with BatchNorm's initial
running statistics (mean 0, variance 1), i.e. hardly at all. Its val R@1 (as `crplace train`
validates) is printed, then the running statistics of the chosen BatchNorm layers are
re-estimated on 20 batches of 16 training + database samples (train-mode forwards without
gradients: no weight changes, what the first steps of any training do to them anyway) and val
R@1 is printed again. A drop means the untrained network's recall rests on un-normalised random
features that training cannot keep, so "training loses to the untrained network" is not evidence
that the triplet loss unlearns places.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def reestimate(model, cache, layers: str, batches: int = 20, batch_size: int = 16) -> None:
    """Train-mode forwards (no gradients) over training + database samples, so that the running
    statistics of the BatchNorm layers chosen by `layers` follow the data; the rest stays in eval."""
    import torch

    from crplace_cli.cache import Needs
    from crplace_cli.loader import iter_batches

    toks = cache.tokens("train") + cache.tokens("database")
    perm = torch.randperm(len(toks), generator=torch.Generator().manual_seed(0)).tolist()
    groups = [[toks[i] for i in perm[s:s + batch_size]] for s in range(0, batch_size * batches, batch_size)]
    model.eval()
    for name, m in model.named_modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.train(layers == "all" or (layers == "backbone") == ("backbone" in name))
    with torch.no_grad():
        for b in iter_batches(cache, groups, Needs.of(model)):
            model(b)
    model.eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache")
    ap.add_argument("--model", default="vdisco")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--layers", default="all", choices=["all", "backbone", "rest"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    import torch

    import models
    from crplace_cli.cache import SampleCache
    from crplace_cli.train import TrainConfig, validate

    torch.set_num_threads(a.threads)
    cache = SampleCache(a.cache, keep_decoded=True)
    torch.manual_seed(0)
    model = models.build_model(a.model, a.preset)
    cfg, cpu = TrainConfig(model=a.model, preset=a.preset), torch.device("cpu")
    out = {"model": a.model, "layers": a.layers, "queries": len(cache.tokens("val"))}
    out["as built"] = validate(model, cache, cpu, cfg)
    reestimate(model, cache, a.layers)
    out["statistics re-estimated"] = validate(model, cache, cpu, cfg)
    if a.json:
        print(json.dumps(out))
        return
    for k in ("as built", "statistics re-estimated"):
        r = out[k]
        print(f"{a.model} {k:24s} R@1 {r['val_r1']:.3f}  R@5 {r['val_r5']:.3f}  R@10 {r['val_r10']:.3f}", flush=True)


if __name__ == "__main__":
    main()
