"""Bounded training memory: gradient caching for the triplet loss, activation checkpointing.

GradCache (Gao et al., 2021), for a loss that couples the samples of a step (a query, its positive
and its k negatives): one step of the paper's recipe is 4 x (1 + 1 + 10) = 48 samples, far more
activations than a GPU holds at once. `grad_cache_step` instead
  1. encodes every sample of the step in chunks without a graph (descriptors only),
  2. takes the loss and its gradient with respect to those descriptors,
  3. re-encodes chunk by chunk with a graph and backpropagates the cached descriptor gradients
     (plus any per-sample loss, such as the depth loss, of that chunk),
so activation memory is that of one chunk. The parameter gradients equal the unchunked step's
exactly when no layer mixes samples: BatchNorm in training mode normalises each chunk by the
chunk's own statistics (as with a smaller batch), so a chunked step then differs slightly from an
unchunked one; BatchNorm running statistics are updated once per chunk (phase 1 does not move
them). Randomness in the forward (Swin-T's stochastic depth in training mode) is replayed: each
chunk's phase-3 forward starts from the RNG state its phase-1 forward started from, so both
draw the same masks (GradCache's "random state snapshot").

Activation checkpointing (`enable_checkpointing`): each block of the image backbone (and with
"all" the FPN neck, the camera lift-splat and every BSF block) keeps only its inputs and
recomputes its activations in the backward (torch.utils.checkpoint, non-reentrant, RNG state
replayed); the recomputation does not update BatchNorm running statistics a second time.
Gradients are unchanged.
"""
from __future__ import annotations

import contextlib
import functools

import torch
from torch.utils.checkpoint import checkpoint

CHECKPOINTING = ("backbone", "all")


def default_chunk(preset: str, device, samples_per_step: int) -> int:
    """`--chunk` when not given. The paper preset: 12 samples on a device with >= 80 GB, scaled
    down with the device's memory (CUDA), 12 on CPU; the small and tiny presets: the whole step."""
    if preset != "paper":
        return samples_per_step
    if torch.device(device).type == "cuda":
        gb = torch.cuda.get_device_properties(torch.device(device)).total_memory / 2**30
        return max(1, min(samples_per_step, int(12 * gb / 80)))
    return min(samples_per_step, 12)


def take(batch, lo: int, hi: int):
    """Samples lo..hi-1 of a `models.batch.Batch` (radar and dynamic points re-indexed from 0)."""
    from models.batch import Batch

    def points(pts, idx):
        keep = (idx >= lo) & (idx < hi)
        return pts[keep], idx[keep] - lo

    rp, rb = points(batch.radar_points, batch.radar_batch)
    dp, db = points(batch.dynamic_points, batch.dynamic_batch)
    return Batch(images=batch.images[lo:hi], intrinsics=batch.intrinsics[lo:hi], cam2lidar=batch.cam2lidar[lo:hi],
                 img_aug=batch.img_aug[lo:hi], radar_points=rp, radar_batch=rb, dynamic_points=dp, dynamic_batch=db,
                 depth=None if batch.depth is None else batch.depth[lo:hi])


def _bn_buffers(net):
    return [(m, m.running_mean.clone(), m.running_var.clone(), m.num_batches_tracked.clone())
            for m in net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and m.track_running_stats
            and m.running_mean is not None]


def _restore(saved) -> None:
    for m, mean, var, n in saved:
        m.running_mean.copy_(mean)
        m.running_var.copy_(var)
        m.num_batches_tracked.copy_(n)


def _rng_state(device):
    """The RNG state a forward on `device` draws from (CPU, plus that CUDA device's)."""
    dev = torch.device(device)
    return torch.get_rng_state(), (torch.cuda.get_rng_state(dev) if dev.type == "cuda" else None)


def _set_rng_state(state, device) -> None:
    torch.set_rng_state(state[0])
    if state[1] is not None:
        torch.cuda.set_rng_state(state[1], torch.device(device))


def _descriptors(out) -> list:
    """The descriptors a step's loss reads: the model's, then any per-stream ones."""
    return [out["descriptor"].float()] + [d.float() for d in out.get("stream_descriptors", ())]


def _coupled_loss(loss_fn, descs: list, stream_weight: float):
    """loss_fn on the model's descriptors plus `stream_weight` x loss_fn on each stream's."""
    loss = loss_fn(descs[0])
    for d in descs[1:]:
        loss = loss + stream_weight * loss_fn(d)
    return loss


def grad_cache_step(net, batch, loss_fn, chunk: int, device, sample_loss=None, autocast=contextlib.nullcontext,
                    no_sync=None, stream_weight: float = 0.0) -> float:
    """One step's backward with memory bounded by `chunk` samples; returns the loss value.

    `batch` holds every sample of the step (on any device; chunks are moved to `device`).
    `loss_fn(descriptors [N, D] float32) -> scalar` is the loss coupling the samples.
    `sample_loss(out, sub_batch) -> (mean, weight)` is an optional per-sample loss averaged with
    weights (the depth loss: its mean over the chunk's pixels with depth, and their count); the
    step's value is sum(mean * weight) / sum(weight), as one unchunked call would give.
    `no_sync` (DDP's `net.no_sync`) defers the gradient all-reduce to the last chunk.
    When the model's output has `stream_descriptors` (models/network.py `stream_heads`), the
    loss adds `stream_weight` x loss_fn of each of them.
    With `chunk >= N` this is one ordinary forward and backward."""
    n = batch.batch_size
    if chunk >= n:
        b = batch.to(device)
        with autocast():
            out = net(b)
        loss = _coupled_loss(loss_fn, _descriptors(out), stream_weight)
        if sample_loss is not None:
            loss = loss + sample_loss(out, b)[0]
        loss.backward()
        return float(loss.detach())
    bounds = [(lo, min(lo + chunk, n)) for lo in range(0, n, chunk)]
    saved = _bn_buffers(net)
    descs, weights, extra, rng = [], [], 0.0, []
    with torch.no_grad():  # phase 1: descriptors of every sample, no graph
        for lo, hi in bounds:
            sub = take(batch, lo, hi).to(device)
            rng.append(_rng_state(device))  # replayed in phase 3 (Swin-T's stochastic depth)
            with autocast():
                out = net(sub)
            descs.append(_descriptors(out))
            if sample_loss is not None:
                m, w = sample_loss(out, sub)
                weights.append(float(w))
                extra += float(m) * float(w)
    _restore(saved)  # only phase 3 moves the BatchNorm running statistics
    # phase 2: loss and d loss / d descriptors (the model's, then each stream's)
    ds = [torch.cat(parts).requires_grad_(True) for parts in zip(*descs)]
    loss = _coupled_loss(loss_fn, ds, stream_weight)
    loss.backward()
    grads = [d.grad for d in ds]
    total_w = max(sum(weights), 1e-12) if weights else 1.0
    for i, (lo, hi) in enumerate(bounds):  # phase 3: re-encode with a graph, push the cached gradients
        ctx = no_sync() if (no_sync is not None and i < len(bounds) - 1) else contextlib.nullcontext()
        with ctx:
            sub = take(batch, lo, hi).to(device)
            _set_rng_state(rng[i], device)
            with autocast():
                out = net(sub)
            surrogate = sum((d * g[lo:hi]).sum() for d, g in zip(_descriptors(out), grads))
            if sample_loss is not None:
                m, w = sample_loss(out, sub)
                surrogate = surrogate + m * (float(w) / total_w)
            surrogate.backward()
    return float(loss.detach()) + (extra / total_w if weights else 0.0)


# ------------------------------------------------------------------------------------------ checkpointing


@contextlib.contextmanager
def _frozen_bn(module):
    """BatchNorm of `module` keeps its running statistics (momentum 0) inside the block."""
    bns = [m for m in module.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in bns]
    counts = [None if m.num_batches_tracked is None else m.num_batches_tracked.clone() for m in bns]
    for m in bns:
        m.momentum = 0.0
    try:
        yield
    finally:
        for m, mom, c in zip(bns, saved, counts):
            m.momentum = mom
            if c is not None:
                m.num_batches_tracked.copy_(c)


def _checkpointed(module, forward, *args):
    if not (torch.is_grad_enabled() and module.training):
        return forward(*args)
    calls = [0]

    def run(*a):
        calls[0] += 1
        if calls[0] == 1:
            return forward(*a)
        with _frozen_bn(module):  # the recomputation in the backward
            return forward(*a)

    return checkpoint(run, *args, use_reentrant=False)


def _wrap(module, method: str = "forward") -> None:
    """`module.method` (an instance attribute shadowing the class's) keeps only its inputs."""
    flag = f"_crplace_checkpointed_{method}"
    if getattr(module, flag, False):
        return
    setattr(module, method, functools.partial(_checkpointed, module, getattr(module, method)))
    setattr(module, flag, True)


def checkpoint_units(model, which: str) -> list[tuple[str, object, str]]:
    """(name, module, method) of the units `which` recomputes, each on its own in the backward.

    "backbone": every residual block of the image backbone (Swin-T: its 12 transformer blocks;
    ResNet: its basic/bottleneck blocks). One checkpoint around the whole backbone would keep
    little: its backward recomputes all of it at once (~2.4 GB per paper-preset sample), which
    is itself the peak; block by block only the blocks' inputs stay, plus one block's activations.
    "all" adds the FPN neck, the camera lift-splat (depth net, frustum cells, softmax depth x
    context splat, BEV downsample convs: `CameraStream.lift_splat`) and every BSF block."""
    units = []
    cam, front, bsf = getattr(model, "camera", None), getattr(model, "front", None), getattr(model, "bsf", None)
    for prefix, owner in (("camera", cam), ("front", front)):
        if owner is not None:
            bb = owner.backbone
            units += [(f"{prefix}.backbone.{n}", b, "forward") for n, b in bb.blocks()] if hasattr(bb, "blocks") \
                else [(f"{prefix}.backbone", bb, "forward")]
    if which == "all":
        if cam is not None:
            units += [("camera.fpn", cam.fpn, "forward"), ("camera.lift_splat", cam, "lift_splat")]
        if bsf is not None:
            units += [(f"bsf.blocks.{i}", blk, "forward") for i, blk in enumerate(bsf.blocks)]
    return units


def enable_checkpointing(model, which: str | None) -> list[str]:
    """Recompute activations in the backward, unit by unit (`checkpoint_units`): the image
    backbone's blocks ("backbone"), or those and the FPN neck, the camera lift-splat and the BSF
    blocks ("all"); returns the wrapped units' names. The state dict and the forward's results
    are unchanged."""
    if not which:
        return []
    if which not in CHECKPOINTING:
        raise ValueError(f"checkpointing {which!r}: choose {' or '.join(CHECKPOINTING)}")
    names = []
    for name, mod, method in checkpoint_units(model, which):
        _wrap(mod, method)
        names.append(name)
    return names
