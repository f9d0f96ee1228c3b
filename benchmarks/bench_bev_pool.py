"""LSS lift + splat at a preset's size: CSR sparse matmul (`lss_pool`) vs chunked index_add_.

Prints median times measured side by side in one run and their ratio, forward (inference) and
forward + backward. Usage: `python benchmarks/bench_bev_pool.py [--preset paper] [--threads 2]`.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from models import example_batch
from models.bev_pool import lss_pool, lss_pool_index_add
from models.camera import CameraStream
from models.config import preset


def timed(fn, reps: int) -> float:
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = preset(args.preset)
    cam = CameraStream(cfg)
    batch = example_batch(cfg, batch_size=1)
    s = cfg.feature_stride
    hw = (cfg.image_size[0] // s, cfg.image_size[1] // s)
    L, D, C = batch.images.shape[1], cfg.depth_bins, cfg.context_channels
    logits = torch.randn(L, D, *hw) * 3
    context = torch.randn(L, *hw, C)
    with torch.inference_mode():
        index = cam.frustum_cells(batch, hw)
        t_geom = timed(lambda: cam.frustum_cells(batch, hw), args.reps)
        prob = logits.softmax(1)
        grid = cfg.camera_grid
        a = lss_pool(prob, context, index, grid, 1)
        b = lss_pool_index_add(prob, context, index, grid, 1)
        err = (a - b).abs().max().item()
        t_csr = timed(lambda: lss_pool(prob, context, index, grid, 1), args.reps)
        t_ia = timed(lambda: lss_pool_index_add(prob, context, index, grid, 1), args.reps)
    p = prob.clone().requires_grad_()
    c = context.clone().requires_grad_()

    def train(pool):
        pool(p, c, index, grid, 1).square().sum().backward()

    t_csr_tr = timed(lambda: train(lss_pool), max(1, args.reps - 1))
    t_ia_tr = timed(lambda: train(lss_pool_index_add), max(1, args.reps - 1))
    n = index.numel()
    print(f"preset {args.preset}: {n:,} frustum points x {C} channels, {args.threads} threads")
    print(f"geometry (frustum cells)      {t_geom:.3f} s")
    print(f"forward   csr {t_csr:.3f} s   index_add {t_ia:.3f} s   ratio csr/index_add {t_csr / t_ia:.2f}")
    print(f"fwd+bwd   csr {t_csr_tr:.3f} s   index_add {t_ia_tr:.3f} s   ratio csr/index_add {t_csr_tr / t_ia_tr:.2f}")
    print(f"max |csr - index_add| {err:.2e}")


if __name__ == "__main__":
    main()
