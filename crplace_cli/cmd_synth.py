"""`crplace synth`: write a synthetic city in the nuScenes on-disk format."""
from __future__ import annotations

import click

from .common import check_writable, command, emit_json, info, progress

SYNTH_EPILOG = """\b
Examples:
  crplace synth city --preset demo                 # 23 scenes, Boston split of a few hundred
  crplace synth /tmp/t --preset tiny --json        # a few seconds; counts on stdout
  crplace synth big --preset large --image-size 800x450 --workers 2 --overwrite

\b
Presets (default image size):
  tiny   5 scenes x 10 samples, 2x2 blocks (320x180)   for unit tests
  demo   23 scenes x 40 samples, 4x3 blocks (400x225)  database/test of a few hundred
  large  340 scenes x 40 samples, 8x6 blocks (800x450)  of the order of the real split
"""


def _parse_size(ctx, param, value):
    if value is None:
        return None
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected WxH, e.g. 800x450") from None
    if w < 32 or h < 18:
        raise click.BadParameter(f"{value!r}: at least 32x18")
    from .synth.generate import MAX_IMAGE_SIZE

    if w > MAX_IMAGE_SIZE[0] or h > MAX_IMAGE_SIZE[1]:
        raise click.BadParameter(f"{value!r}: at most {MAX_IMAGE_SIZE[0]}x{MAX_IMAGE_SIZE[1]}")
    return (w, h)


def register(group) -> None:
    """Add this module's subcommands to the `crplace` group."""

    @command(group, "synth", help="Generate a synthetic city (cameras, radar, LiDAR, annotations) in the nuScenes "
             "v1.0 on-disk format: a street grid driven through many times over more than 105 days, some scenes in "
             "rain or at night. The same seed gives the same files.", epilog=SYNTH_EPILOG)
    @click.argument("out", type=click.Path(file_okay=False))
    @click.option("--preset", type=click.Choice(["tiny", "demo", "large"]), default="demo", show_default=True,
                  help="Size of the dataset (see below).")
    @click.option("--seed", type=int, default=0, show_default=True, help="Random seed of the city and the runs.")
    @click.option("--version", "version", default="v1.0-mini", show_default=True, help="Table folder name (version).")
    @click.option("--image-size", callback=_parse_size, metavar="WxH",
                  help="Camera image size; intrinsics are scaled to it [default: per preset, see below].")
    @click.option("--workers", type=click.IntRange(1, 64), default=2, show_default=True, help="Worker processes.")
    @click.option("--overwrite", is_flag=True, help="Replace OUT if it exists and is not empty.")
    @click.option("--json", "as_json", is_flag=True, help="Print what was written as JSON on stdout.")
    def synth(out, preset, seed, version, image_size, workers, overwrite, as_json):
        from .synth.generate import SynthOptions, generate

        check_writable(out, "dataset", folder=True)
        opts = SynthOptions(preset=preset, seed=seed, version=version, image_size=image_size, workers=workers,
                            overwrite=overwrite)
        res = generate(out, opts, progress=progress)
        t = res["tables"]
        info(f"wrote {res['out']}: {t['scene']} scenes, {t['sample']} samples, {t['sample_data']} sample_data, "
             f"{t['sample_annotation']} annotations, {res['bytes'] / 1e6:.1f} MB in {res['seconds']:.1f} s")
        if res["split"]:
            info("Boston split: " + ", ".join(f"{k} {v['n']} ({v['rain']} rain, {v['night']} night)" for k, v in res["split"].items()))
        if as_json:
            emit_json(res)
