"""`crplace show`: one sample as a picture -- six cameras, radar points static vs dynamic, and with
a checkpoint what the network makes of it (BAMG mask, fused BEV, polar map, DFT magnitude)."""
from __future__ import annotations

import click

from .common import check_writable, command, info
from .errors import CRPlaceError


def network_views(model, batch, device) -> dict:
    """numpy pictures of one sample's forward pass: `mask` [G, G] (None without BAMG),
    `bev_norm` [G, G] (L2 norm over the fused BEV's channels), `polar` [rings, S] (the
    yaw signature: the DFT head's 1-channel polar map) and `crop` (the DFT block the descriptor
    keeps; None for other heads)."""
    import torch

    with torch.inference_mode():
        out = model(batch.to(device))
    if out.get("bev") is None:
        raise CRPlaceError(f"model {model.config.variant} has no BEV to show (netvlad-front)")
    mask = out.get("mask")
    return {"mask": None if mask is None else mask[0, 0].float().cpu().numpy(),
            "bev_norm": torch.linalg.vector_norm(out["bev"][0].float(), dim=0).cpu().numpy(),
            "polar": out["yaw_signature"][0].float().cpu().numpy(),
            "crop": model.config.dft_crop if model.config.aggregator == "dft" else None,
            "axes": model.config.dft_axes, "norm": model.config.polar_norm,
            "maps": model.config.dft_channels if model.config.aggregator == "dft" else 1}


def show_sample(source: str, token: str, out: str, checkpoint: str | None = None, device: str = "auto") -> str:
    """Draw `token` of a cache or dataroot to `out` (PNG); see `viz.plot_sample`."""
    from . import viz
    from .samples import describe, open_samples, radar_xy

    model = dev = None
    half_range = 51.2
    if checkpoint:
        from .encode import load_model, resolve_device

        dev = resolve_device(device)
        model = load_model(checkpoint, dev)[0]
        half_range = model.config.half_range
    src = open_samples(source, None if model is None else tuple(model.config.image_size),
                       "crop" if model is None else model.config.image_fit)
    try:
        sample = src.sample(token)
        d = describe(src, token)
        static, dynamic = radar_xy(src, sample)
        views = network_views(model, src.batch([token]), dev) if model is not None else None
    finally:
        src.close()
    title = f"{token}  scene {d['scene']}  x {d['x']:.1f} y {d['y']:.1f}" + (
        f"  [{model.config.variant}: {checkpoint}]" if model is not None else "")
    return viz.plot_sample(out, sample["images"], static, dynamic, title, half_range, views)


def register(group) -> None:
    """Add `show` to the `crplace` group."""

    @command(group, "show", help="Draw one sample: six cameras, radar points, and the network's BEV views.",
             epilog="""\b
Examples:
  crplace show cache 3f2a...e1 -o sample.png
  crplace show /data/nuscenes 3f2a...e1 -o sample.png --checkpoint run/best.pt
  crplace query map.h5 queries.h5 --json | jq -r .query | head -1 | xargs -I{} crplace show cache {} -o q.png
With --checkpoint the picture adds the BAMG background mask over the BEV (masked cells in
orange, dynamic points as crosses), the fused BEV's channel norm, the 1-channel polar map and
its DFT magnitude (the block the descriptor keeps is boxed).""")
    @click.argument("source", metavar="CACHE_OR_DATAROOT")
    @click.argument("token", metavar="TOKEN")
    @click.option("-o", "--output", "out", required=True, type=click.Path(dir_okay=False), help="PNG to write.")
    @click.option("--checkpoint", type=click.Path(dir_okay=False), default=None, help="Also draw this model's views of the sample.")
    @click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
    def show(source, token, out, checkpoint, device):
        from .guards import check_outputs

        check_outputs([out], [source, checkpoint])
        check_writable(out, "picture")
        path = show_sample(source, token, out, checkpoint, device)
        info(f"wrote {path}")
