"""Where does the camera path lose place information? Val R@1 of descriptors read along it.

    python benchmarks/camera_path_recall.py (RUN/epochN.pt | untrained [--set KEY=VALUE]) CACHE [--queries val] [--json]

For a CRPlace-family model (a checkpoint, or an untrained `crplace`/small network with --seed),
each val query is matched to its nearest database sample (L2, hit within 9 m, as the baselines)
with four descriptors read at successive points of the camera stream:
  backbone   the image backbone's last (stride-32) features, average-pooled per camera onto a 3x8
             grid, each camera's block centred and unit-normalised, the six blocks concatenated;
  fpn        the same of the FPN output (stride 8), what the depth/context net reads;
  camera_bev the camera BEV after lift-splat and downsampling, flattened, centred, unit-normalised;
  radar_bev  the same of the radar stream's BEV (models that read radar);
  fused_bev  the same of the BEV the head reads (after fusion and the BEV encoder);
  polar_maps the DFT head's polar maps (after its conv, before the |FFT|), flattened, centred,
             unit-normalised: not rotation invariant; the gap to `model` is what the magnitude
             discards (issue 9, finding 105: .563 against .465 for a bevfusion-c trained with the depth loss);
  model      the model's own descriptor (the fused BEV through its head);
  camera_head, radar_head (fusion models) F_C and F_R on their own through the model's head (or
             through the stream heads of a model trained with `train --stream-loss` and
             `stream_heads=separate`): how good a descriptor each stream makes by itself, against
             what the fusion makes of both.
With --oracle-depth (a cache with LiDAR depth), two more, both the lifted camera map before the
downsampling convs (average-pooled to 16x16, flattened, centred, unit-normalised), splatted with
the model's own `camera_pool`:
  lift        with the depth net's distribution, as the model lifts;
  lift_oracle with the LiDAR depth instead: per feature cell the one-hot bin of its nearest LiDAR
              depth (the depth loss's target, models/depth.py), a uniform distribution where the
              cell has none. The gap between the two is what the depth estimate loses (issue 9,
              finding 101: untrained, `camera_pool=mean` with the LiDAR depth held val R@1 .648,
              above random-cnn's .606, where the depth net's lift held .423).
A figure that falls from one stage to the next says where the information goes (issue 9, finding
58: on 64x192 crops the backbone stage already holds half of what it holds on whole frames, and a
trained crplace's radar BEV alone held as much as its descriptor). Compare with
`benchmarks/input_thumbnail.py` (the non-learned thumbnail of the same images).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

STAGES = ("backbone", "fpn", "camera_bev", "radar_bev", "fused_bev", "polar_maps", "model", "camera_head", "radar_head")
ORACLE_STAGES = ("lift", "lift_oracle")    # with --oracle-depth
GRID = (3, 8)


def _unit(v):
    v = v.reshape(v.shape[0], -1)
    v = v - v.mean(1, keepdim=True)
    return v / (v.norm(dim=1, keepdim=True) + 1e-6)


def forward_stages(net, batch):
    """One forward pass without a graph: ({"fpn": the FPN output, "camera": the camera stream's
    output dict, "radar_bev": the radar stream's BEV (models that read radar)}, the model's output),
    the streams' outputs read by forward hooks."""
    import torch

    seen = {}

    def keep(name):
        return lambda module, inputs, output: seen.__setitem__(name, output)

    streams = {"fpn": net.camera.fpn, "camera": net.camera}
    if getattr(net, "radar", None) is not None:
        streams["radar_bev"] = net.radar
    hooks = [m.register_forward_hook(keep(k)) for k, m in streams.items()]
    try:
        with torch.no_grad():
            whole = net(batch)
    finally:
        for h in hooks:
            h.remove()
    return seen, whole


def bev_maps(seen, whole) -> dict:
    """{"camera_bev", "radar_bev" (models that read radar), "fused_bev": the BEV the head reads}:
    [B, C, G, G] float32 tensors from `forward_stages`' results."""
    out = {"camera_bev": seen["camera"]["bev"].float(), "fused_bev": whole["bev"].float()}
    if "radar_bev" in seen:
        out["radar_bev"] = seen["radar_bev"].float()
    return out


def lifted_maps(net, batch, fpn) -> dict:
    """{"lift", "lift_oracle"}: [B, C, G, G] camera maps before the downsampling convs, splatted
    with the depth net's distribution and with the batch's LiDAR depth (one-hot per feature cell,
    `models.depth.depth_targets`; uniform where a cell has no depth), from the FPN output `fpn`
    that `forward_stages` read (so the backbone does not run twice)."""
    import torch

    from models.depth import depth_targets

    cam = net.camera
    with torch.no_grad():
        logits, context, index = cam.view_transform(fpn, batch)
        target = depth_targets(batch.depth, cam.cfg).permute(0, 3, 1, 2)                 # [L, D, h, w]
        oracle = target * 30.0                       # softmax ~ one-hot; all-zero cells -> uniform
        B = batch.images.shape[0]
        return {"lift": cam.pool(logits, context, index, B).float(),
                "lift_oracle": cam.pool(oracle.to(logits.dtype), context, index, B).float()}


def stage_descriptors(net, batch) -> dict:
    """{stage: [B, d] float32 array} for one batch (see the module doc), from one forward pass;
    radar_bev only for a model that reads radar; lift and lift_oracle when the batch has depth."""
    import torch
    import torch.nn.functional as F

    B, N = batch.images.shape[:2]
    seen, whole = forward_stages(net, batch)

    def per_camera(x):  # [B * N, C, h, w] -> [B, N * C * 3 * 8], each camera's block on its own
        p = F.adaptive_avg_pool2d(x.float(), GRID).reshape(B, N, -1)
        return torch.cat([_unit(p[:, n]) for n in range(N)], 1)

    out = {"backbone": per_camera(seen["camera"]["image_features"]), "fpn": per_camera(seen["fpn"]),
           "model": whole["descriptor"].float(), **{k: _unit(v) for k, v in bev_maps(seen, whole).items()}}
    if hasattr(net.head, "polar_map"):  # the DFT head: its polar maps before the |FFT|
        with torch.no_grad():
            out["polar_maps"] = _unit(net.head.polar_map(whole["bev"].float()).float())
    if "radar_bev" in seen and net.head is not None:  # each stream through the head (or its stream head)
        with torch.no_grad():
            for name, head, x in zip(("camera_head", "radar_head"), net.stream_heads(), (seen["camera"]["bev"], seen["radar_bev"])):
                out[name] = head(x.float())[0].float()
    if batch.depth is not None:
        out.update({k: _unit(F.adaptive_avg_pool2d(v, 16)) for k, v in lifted_maps(net, batch, seen["fpn"]).items()})
    return {k: v.detach().numpy() for k, v in out.items()}


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """The checkpoint / cache / query-set arguments this script and bev_structure.py share."""
    ap.add_argument("checkpoint", help="a checkpoint, or 'untrained' (crplace, small preset)")
    ap.add_argument("cache")
    ap.add_argument("--queries", dest="query_set", default="val", help="query set of the split (default val: the test set steers nothing)")
    ap.add_argument("--seed", type=int, default=0, help="of the untrained network")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="model config override of the untrained network (as crplace train --set), repeatable")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--oracle-depth", action="store_true",
                    help="also the lifted camera map with the depth net's and with the LiDAR depth (stages lift, lift_oracle)")


def open_inputs(a):
    """(network in eval mode, SampleCache) for parsed `add_arguments` options; exits with a
    one-line message for a model without an LSS camera stream."""
    import torch

    import models
    from crplace_cli.cache import SampleCache

    torch.set_num_threads(a.threads)
    cache = SampleCache(a.cache)
    if a.checkpoint == "untrained":
        from crplace_cli.cmd_train import parse_set_options

        torch.manual_seed(a.seed)
        net = models.build_model("crplace", preset="small", **{"image_size": cache.image_size, "image_fit": cache.image_fit,
                                                               **parse_set_options(a.sets)})
    else:
        net = models.load_checkpoint(a.checkpoint, map_location="cpu")
    if getattr(net, "camera", None) is None:
        sys.exit(f"{a.checkpoint}: the model has no LSS camera stream")
    return net.eval(), cache


def describe(net, cache, tokens, fn, batch: int = 16, depth: bool = False) -> dict:
    """{key: rows of every token} of `fn(net, batch) -> {key: [B, ...] array}` over `tokens` in
    batches (with the LiDAR depth maps when `depth`)."""
    from crplace_cli.cache import Needs

    needs = Needs.of(net, depth=depth)
    parts = [fn(net, cache.batch(tokens[i:i + batch], needs=needs)) for i in range(0, len(tokens), batch)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(ap)
    a = ap.parse_args(argv)
    from crplace_cli.baselines import top1_hits

    net, cache = open_inputs(a)
    db_tok, q_tok = cache.tokens("database"), cache.tokens(a.query_set)
    if a.oracle_depth and not cache.has_depth:
        sys.exit(f"{a.cache}: the cache has no LiDAR depth maps (--oracle-depth needs them)")
    db, q = (describe(net, cache, t, stage_descriptors, a.batch, a.oracle_depth) for t in (db_tok, q_tok))
    db_xy, q_xy = cache.meta(db_tok)["xy"], cache.meta(q_tok)["xy"]
    r1 = {k: float(top1_hits(q[k], q_xy, db[k], db_xy).mean()) for k in STAGES + ORACLE_STAGES if k in q}
    if a.json:
        print(json.dumps({"checkpoint": a.checkpoint, "set": a.query_set, "queries": len(q_tok), "r1": r1}))
        return 0
    print(f"{a.checkpoint} on {a.cache} ({cache.image_fit} fit), {a.query_set} R@1 over {len(q_tok)} queries:")
    for k in r1:
        print(f"  {k:10s} {r1[k]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
