"""Contact sheet of one synthetic sample: the six cameras, the radar BEV and the LiDAR BEV.

    python docs/make_contact_sheet.py [DATAROOT] [-o docs/contact_sheet.png]

Without DATAROOT it generates the `tiny` preset (at 480x270) in a temporary folder first. Reads the
files like any nuScenes reader would (tables, calibrations, ego poses), so the sheet also shows that
the geometry is consistent: radar (coloured by speed) and LiDAR land on the same walls.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crplace_cli.nuscenes.geometry import apply  # noqa: E402
from crplace_cli.nuscenes.lidar import read_lidar_bin  # noqa: E402
from crplace_cli.nuscenes.pcd import read_radar_pcd  # noqa: E402
from crplace_cli.nuscenes.tables import open_dataset  # noqa: E402

LAYOUT = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")


def pick_sample(ds, want: str):
    """A mid-scene sample of the first scene whose description contains `want` ('' = the first
    scene in clear weather by day)."""
    for scene in ds.scenes():
        c = ds.conditions(scene)
        if (want.lower() in scene["description"].lower()) if want else not (c["rain"] or c["night"]):
            samples = ds.scene_samples(scene)
            return scene, samples[len(samples) // 2]
    scene = ds.scenes()[0]
    samples = ds.scene_samples(scene)
    return scene, samples[len(samples) // 2]


def make_sheet(dataroot, version: str, out: Path, want: str = "") -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    ds = open_dataset(dataroot, version)
    scene, sample = pick_sample(ds, want)
    fig = plt.figure(figsize=(15, 8.2))
    gs = fig.add_gridspec(2, 5, width_ratios=[1, 1, 1, 0.95, 0.95])
    for r, row in enumerate(LAYOUT):
        for c, ch in enumerate(row):
            ax = fig.add_subplot(gs[r, c])
            ax.imshow(Image.open(ds.path(ds.sample_data(sample, ch))))
            ax.set_title(ch, fontsize=9)
            ax.axis("off")
    lidar_sd = ds.sample_data(sample, "LIDAR_TOP")
    to_ego_now = ds.ego_to_global(lidar_sd, inverse=True)
    ax = fig.add_subplot(gs[0, 3:])
    for ch in RADARS:
        for sd in ds.sweeps(ds.sample_data(sample, ch), 6):
            pts = read_radar_pcd(ds.path(sd))
            if not len(pts):
                continue
            xyz = apply(to_ego_now @ ds.ego_to_global(sd) @ ds.sensor_to_ego(sd), pts[:, :3])
            speed = np.hypot(pts[:, 8], pts[:, 9])
            ax.scatter(xyz[:, 0], xyz[:, 1], c=np.clip(speed, 0, 8), cmap="coolwarm", vmin=0, vmax=8, s=6)
    ax.set_title("radar, 5 sensors x 6 sweeps (ego frame; colour = compensated speed)", fontsize=9)
    _bev_axes(ax)
    ax = fig.add_subplot(gs[1, 3:])
    lp = read_lidar_bin(ds.path(lidar_sd))
    xyz = apply(ds.sensor_to_ego(lidar_sd), lp[:, :3].astype(np.float64))
    keep = xyz[:, 2] > 0.3
    ax.scatter(xyz[keep, 0], xyz[keep, 1], c=np.clip(xyz[keep, 2], 0, 8), cmap="viridis", s=0.3)
    ax.set_title(f"LIDAR_TOP, {len(lp)} points (ego frame, above 0.3 m; colour = height)", fontsize=9)
    _bev_axes(ax)
    fig.suptitle(f"crplace synth: {scene['name']} - {scene['description']}", fontsize=11)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


def _bev_axes(ax):
    ax.plot([0], [0], "k^", ms=8)
    ax.set_xlim(-50, 50)
    ax.set_ylim(-50, 50)
    ax.set_aspect("equal")
    ax.set_xlabel("x forward (m)", fontsize=8)
    ax.set_ylabel("y left (m)", fontsize=8)
    ax.tick_params(labelsize=7)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataroot", nargs="?")
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--scene", default="", help="pick the first scene whose description contains this")
    ap.add_argument("-o", "--out", default=str(Path(__file__).resolve().parent / "contact_sheet.png"))
    args = ap.parse_args(argv)
    if args.dataroot:
        print(make_sheet(args.dataroot, args.version, Path(args.out), args.scene))
        return
    from crplace_cli.synth.generate import SynthOptions, generate
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "city"
        generate(root, SynthOptions(preset="tiny", seed=0, version=args.version, image_size=(480, 270)))
        print(make_sheet(root, args.version, Path(args.out), args.scene))


if __name__ == "__main__":
    main()
