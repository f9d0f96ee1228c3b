"""THE loader: batches of cache samples decoded in worker processes, for training, validation
and build-db alike.

`iter_batches(cache, token_batches, needs, workers=N, device=d)` yields one `models.batch.Batch`
per list of tokens, in order, each exactly `cache.batch(tokens, needs=needs)`. With N > 0 a
`torch.utils.data.DataLoader` decodes (HDF5 read, JPEG decode, depth rasterising, collate) in N
worker processes, `prefetch` batches ahead per worker, so decoding overlaps the model's compute;
on CUDA the batches come in pinned memory and are copied with `non_blocking`. N = 0 decodes in
the calling process (no overlap), as before.

`needs` (`cache.Needs`, normally `Needs.of(model)`) says what is read: a radar-only model never
decodes a JPEG or a depth map, a camera-only model never reads radar.

`--loader-workers` sets N; it is not torch's intra-op thread count (`--workers`/`--threads`).
"""
from __future__ import annotations

import os

import torch
from torch.utils.data import DataLoader, Dataset

from .cache import Needs, SampleCache, collate


def default_workers(device="cpu") -> int:
    """Loader workers when the user gives none. CUDA: one per two CPU cores, 1 to 8 (the model's
    host threads need the rest). CPU: 0 -- decoding is a few percent of a CPU forward
    (benchmarks/bench_encode.py) and a worker would take cores from torch's threads."""
    import torch

    if torch.device(device).type != "cuda":
        return 0
    return max(1, min(8, (os.cpu_count() or 2) // 2))


class SampleDataset(Dataset):
    """Item i is
    `cache.decode(tokens[i], needs)`. Picklable: the cache reopens its HDF5 file in a worker."""

    def __init__(self, cache: SampleCache, tokens: list, needs: Needs):
        self.cache, self.tokens, self.needs = cache, list(tokens), needs

    def __len__(self) -> int:
        return len(self.tokens)

    def __getitem__(self, i: int) -> dict:
        return self.cache.decode(self.tokens[i], self.needs)


def _consecutive(sizes):
    s = 0
    for n in sizes:
        yield list(range(s, s + n))
        s += n


def iter_batches(cache: SampleCache, token_batches, needs: Needs, *, workers: int = 0, device=None,
                 prefetch: int = 2):
    """Yield a Batch (on `device` when given) for each list of tokens in `token_batches`, in order.
    A cache opened with `keep_decoded` decodes here, once, whatever `workers` says (worker
    processes would each keep their own copy)."""
    token_batches = [list(t) for t in token_batches]
    if not token_batches:
        return
    dev = torch.device(device) if device is not None else None
    cuda = dev is not None and dev.type == "cuda"
    if workers <= 0 or cache._decoded is not None:  # in-memory mode: decode once, here, and keep
        for toks in token_batches:
            b = cache.batch(toks, needs=needs)
            yield b.to(dev) if dev is not None else b
        return
    ds = SampleDataset(cache, [t for toks in token_batches for t in toks], needs)
    dl = DataLoader(ds, batch_sampler=list(_consecutive(len(t) for t in token_batches)), collate_fn=collate,
                    num_workers=min(workers, len(token_batches)), pin_memory=cuda, prefetch_factor=prefetch)
    for b in dl:
        yield b.to(dev, non_blocking=cuda) if dev is not None else b
