"""What does each modality give a trained fusion model? Val recall with one of them removed at inference.

    .venv/bin/python benchmarks/modality_ablation.py RUN/best.pt CACHE [--threads 1] [--json]

Val queries against the whole database (as `crplace train` validates), three times: as is, with
the six camera images blanked (what `--augment camera_dropout` does in training) and with every
static radar point dropped. A model whose recall hardly moves without a modality does not use it.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def recall(model, cache, aug) -> dict:
    """Val R@1/5/10 as `crplace train` validates (whole database, its pos_radius), each loaded
    batch passed through the augmentation `aug` (None: as is) before it is encoded."""
    import torch

    from crplace_cli.augment import augment_batch
    from crplace_cli.train import TrainConfig, validate

    def transform(b):
        return augment_batch(b, aug, torch.Generator().manual_seed(0))

    r = validate(model, cache, torch.device("cpu"), TrainConfig(), transform=None if aug is None else transform)
    return {k[len("val_"):]: float(v) for k, v in r.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("cache")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    import torch

    import models
    from crplace_cli.augment import Augment
    from crplace_cli.cache import SampleCache

    torch.set_num_threads(a.threads)
    model = models.load_checkpoint(a.checkpoint, map_location="cpu").eval()
    cache = SampleCache(a.cache, keep_decoded=True)
    out = {"queries": len(cache.tokens("val"))}
    for name, aug in (("full", None), ("no camera", Augment(camera_dropout=1.0)), ("no radar", Augment(radar_dropout=1.0))):
        out[name] = recall(model, cache, aug)
        if not a.json:
            r = out[name]
            print(f"{name:10s} R@1 {r['r1']:.3f}  R@5 {r['r5']:.3f}  R@10 {r['r10']:.3f}", flush=True)
    if a.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
