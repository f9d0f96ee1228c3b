"""Where the demo's training memory goes (issue 14 item 4): resident memory of one process, phase
by phase, as `crplace demo` trains (small preset, in-batch mining, decoded samples in memory).

    .venv/bin/python benchmarks/bench_demo_memory.py --cache demo-work/cache

Phases, each with its peak RSS (a thread samples /proc/self/statm every 5 ms) and its growth over
the phase before:
  imports      torch, models, crplace_cli
  model        the network + SGD optimiser (momentum buffers after one step are in `step`)
  in-memory    every database / train / val sample decoded and kept (what `--in-memory` holds):
               also the bytes of the kept arrays, counted directly
  step         one training step of the demo's shape (batch 8 -> 8 queries + 8 positives = 16
               samples, forward + backward + optimiser step): activations and gradients
  validation   encoding one eval batch (16 samples) without a graph
  faiss        a flat index over as many random 512-d descriptors as the database has
  train()      then the real thing: `crplace_cli.train.train` with the demo's budget for one epoch
               of `--steps` steps (augmentation, loader, validation over the whole database), in
               this process, with everything above released first
It prints one table; numbers depend on the allocator (glibc returns large blocks to the OS, so
a phase's peak is mostly its own).
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
PAGE = resource.getpagesize()


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20


class Sampler:
    """Peak RSS between mark() calls, sampled on a thread."""

    def __init__(self):
        self.peak, self._stop = rss_mb(), False
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self):
        while not self._stop:
            self.peak = max(self.peak, rss_mb())
            time.sleep(0.005)

    def mark(self) -> tuple[float, float]:
        """(peak since the last mark, RSS now); resets the peak."""
        time.sleep(0.02)
        now = rss_mb()
        peak, self.peak = max(self.peak, now), now
        return peak, now


def demo_model(cache):
    """The demo's TrainConfig fields that a step uses, its small CRPlace model (seed 0), SGD, and
    what the model reads from `cache`."""
    import torch

    import models
    from crplace_cli.cache import Needs
    from crplace_cli.demo import DemoConfig, model_overrides
    from crplace_cli.train import TrainConfig, make_optimizer

    demo = DemoConfig()
    cfg = TrainConfig(model=demo.model, preset=demo.preset, batch_size=demo.batch_size, lr=demo.lr)
    torch.manual_seed(0)
    model = models.build_model(cfg.model, preset=cfg.preset, image_size=tuple(cache.image_size), image_fit=cache.image_fit,
                               **model_overrides(demo))    # the demo's options: its image backbone frozen
    return cfg, model, make_optimizer(model, cfg), Needs.of(model, depth=False)


def demo_step(cfg, model, opt, cache, tokens, needs, seconds: dict | None = None) -> None:
    """One training step of the demo's shape on `tokens` (batch_size queries, then as many
    positives): forward, in-batch triplet loss (every other sample a negative), backward, SGD.
    `seconds`, if given, receives the time of each phase (decode, forward + loss, backward, optimiser)."""
    import time

    import numpy as np
    import torch

    from crplace_cli.cache import collate
    from crplace_cli.train import inbatch_triplet_loss

    laps = {}
    clock = time.perf_counter()

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        laps[name], clock = now - clock, now

    b = cfg.batch_size
    batch = collate([cache.decode(t, needs) for t in tokens])
    lap("decode")
    xy = torch.as_tensor(np.asarray(cache.meta(tokens)["xy"]), dtype=torch.float32)
    model.train()
    out = model(batch)["descriptor"]
    loss = inbatch_triplet_loss(out[:b], out[b:], xy[:b], xy[b:] + 100.0, cfg.negatives, cfg.margin, cfg.neg_radius)
    lap("forward + loss")
    opt.zero_grad(set_to_none=True)
    (loss + 0.0 * out.sum()).backward()
    lap("backward")
    opt.step()
    lap("optimiser")
    if seconds is not None:
        seconds.update(laps)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", required=True, help="a sample cache at the small preset's 64x192 (the demo's)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=3, help="training steps of the train() phase")
    a = ap.parse_args(argv)
    s = Sampler()
    rows = []

    def phase(name, what=""):
        peak, now = s.mark()
        base = rows[-1][3] if rows else 0.0
        rows.append((name, peak, peak - base, now, what))

    import numpy as np
    import torch

    from crplace_cli.cache import SampleCache, collate
    from crplace_cli.demo import DemoConfig
    from crplace_cli.demo import train_config as demo_train_config

    torch.set_num_threads(a.threads)
    phase("imports")
    demo = DemoConfig()
    cache = SampleCache(a.cache, keep_decoded=True)
    cfg, model, opt, needs = demo_model(cache)
    params_mb = sum(p.numel() * p.element_size() for p in model.parameters()) / 2**20
    phase("model", f"{params_mb:.0f} MB of parameters")

    tokens = [t for st in ("database", "train", "val") for t in cache.tokens(st)]
    held = 0
    for t in tokens:
        d = cache.decode(t, needs)
        held += sum(v.nbytes for v in d.values() if isinstance(v, np.ndarray))
    phase("in-memory", f"{len(tokens)} samples, {held / 2**20:.0f} MB of arrays ({held / len(tokens) / 1024:.0f} KB each)")

    from crplace_cli.train import _autocast, cpu_has_native_bf16

    b = cfg.batch_size
    with _autocast(torch.device("cpu"), cfg.amp):  # as train() does: bf16 where the CPU has it
        demo_step(cfg, model, opt, cache, cache.tokens("train")[: 2 * b], needs)
    opt.zero_grad(set_to_none=True)
    bf16 = cfg.amp and cpu_has_native_bf16()
    phase("step", f"{2 * b} samples, forward + backward + SGD step, {'bf16 autocast' if bf16 else 'fp32'}")

    model.eval()
    with torch.inference_mode(), _autocast(torch.device("cpu"), cfg.amp):
        model(collate([cache.decode(t, needs) for t in cache.tokens("val")[:16]]))
    phase("validation", "16 samples, no graph")

    import faiss

    n_db = len(cache.tokens("database"))
    index = faiss.IndexFlatL2(512)
    index.add(np.random.default_rng(0).standard_normal((n_db, 512)).astype(np.float32))
    phase("faiss", f"flat index of {n_db} x 512")

    import dataclasses
    import gc
    import tempfile

    from crplace_cli.train import train

    del model, opt, index, cache
    gc.collect()
    phase("released")
    full = dataclasses.replace(demo_train_config(demo), epochs=1, max_queries=demo.batch_size * a.steps)
    with tempfile.TemporaryDirectory() as tmp:
        train(a.cache, os.path.join(tmp, "run"), full, log=lambda m: None)
    phase("train()", f"1 epoch of {a.steps} steps + validation, the demo's TrainConfig fields: "
                     f"in_memory={full.in_memory}, loader_workers={full.loader_workers}, augment={bool(full.augment)}")

    print("| phase | peak RSS MB | peak over the previous phase's end MB | RSS at end MB | what |\n|---|---|---|---|---|")
    for name, peak, grow, now, what in rows:
        print(f"| {name} | {peak:.0f} | {grow:+.0f} | {now:.0f} | {what} |")
    print(f"\nprocess peak (getrusage): {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
