"""The pieces of benchmarks/gpu_check.sh (issue 10 item 6); each prints one JSON line.

    python benchmarks/gpu_check.py encode          # encode 32 paper-preset samples on CUDA
    python benchmarks/gpu_check.py exactness       # CUDA vs CPU forward on one sample
    torchrun --nproc_per_node 2 benchmarks/gpu_check.py ddp   # one 2-process DDP GradCache step
(the training step itself is benchmarks/bench_train_memory.py --device cuda --bf16).
"""
from __future__ import annotations

import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# CUDA vs CPU: float32 everywhere (TF32 off); descriptors are L2-normalised, so an absolute
# tolerance on them is a relative one. Summation order differs between the devices.
EXACT_ATOL = 1e-3


def encode(n: int = 32, batch_size: int = 8) -> dict:
    import torch

    import models

    torch.manual_seed(0)
    net = models.build_model("crplace", "paper").cuda().eval()
    batches = [models.example_batch("paper", batch_size=batch_size, seed=s).to("cuda") for s in range(n // batch_size)]
    with torch.inference_mode(), torch.autocast("cuda", dtype=torch.bfloat16):
        net(batches[0])
        torch.cuda.synchronize()
        t = time.perf_counter()
        for b in batches:
            d = net(b)["descriptor"]
        torch.cuda.synchronize()
    dt = time.perf_counter() - t
    return {"check": "encode", "samples": n, "batch_size": batch_size, "samples_per_s": round(n / dt, 2),
            "finite": bool(torch.isfinite(d).all()), "max_memory_gb": round(torch.cuda.max_memory_allocated() / 2**30, 2)}


def exactness() -> dict:
    import torch

    import models

    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    torch.manual_seed(0)
    net = models.build_model("crplace", "paper").eval()
    b = models.example_batch("paper", batch_size=1, seed=3)
    with torch.inference_mode():
        cpu = net(b)
        gpu = net.cuda()(b.to("cuda"))
    diff = float((gpu["descriptor"].cpu() - cpu["descriptor"]).abs().max())
    ydiff = float((gpu["yaw_signature"].cpu() - cpu["yaw_signature"]).abs().max() / cpu["yaw_signature"].abs().max())
    return {"check": "exactness", "descriptor_max_abs_diff": diff, "yaw_signature_max_rel_diff": ydiff,
            "tolerance": EXACT_ATOL, "ok": diff <= EXACT_ATOL}


def ddp() -> dict:
    import torch
    import torch.distributed as dist

    import models
    from crplace_cli.gradcache import grad_cache_step
    from crplace_cli.train import triplet_loss

    dist.init_process_group("nccl")
    rank = dist.get_rank()
    torch.cuda.set_device(rank)
    torch.manual_seed(0)
    net = models.build_model("crplace", "paper").cuda().train()
    ddp_net = torch.nn.parallel.DistributedDataParallel(net, device_ids=[rank], find_unused_parameters=True)
    t, k = 1, 4
    batch = models.example_batch("paper", batch_size=t * (2 + k), seed=rank)

    def loss_fn(d):
        return triplet_loss(d[:t], d[t:2 * t], d[2 * t:].reshape(t, k, -1), 0.1)

    start = time.perf_counter()
    loss = grad_cache_step(ddp_net, batch, loss_fn, 3, "cuda", autocast=lambda: torch.autocast("cuda", dtype=torch.bfloat16),
                           no_sync=ddp_net.no_sync)
    g = torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None])
    lo, hi = g.clone(), g.clone()
    dist.all_reduce(lo, dist.ReduceOp.MIN)
    dist.all_reduce(hi, dist.ReduceOp.MAX)
    out = {"check": "ddp", "world_size": dist.get_world_size(), "loss": loss, "seconds": round(time.perf_counter() - start, 1),
           "grads_equal_across_ranks": bool(torch.equal(lo, hi))}
    dist.destroy_process_group()
    return out if rank == 0 else {}


if __name__ == "__main__":
    res = {"encode": encode, "exactness": exactness, "ddp": ddp}[sys.argv[1]]()
    if res:
        print(json.dumps(res), flush=True)
