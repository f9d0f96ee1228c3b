"""`crplace synth` writes exactly the bytes it wrote before it was made faster (issue 14).

tests/data/synth_tiny_64x36_sha256.json holds, per folder of `synth --preset tiny --image-size 64x36
--seed 0`, the number of files and one sha256 over their names and contents. It was written by the
generator as it was before the speed-up (commit eff84f9), so the vectorised ray casting, shading
and radar must reproduce those files bit for bit.

The images and point clouds go through numpy's sin, cos, exp, ... whose last bit may differ between
CPUs (SIMD implementations); the fixture holds one manifest per fingerprint of those functions
(each written by the pre-speed-up generator, `git archive eff84f9`, on such a CPU), and on a CPU
with no manifest the comparison cannot be made and the test says so. A fingerprint may hold more
than one manifest (`also`): on 2026-12-24 an AMD EPYC with the same numpy fingerprint as the
2026-12-16 one wrote other v1.0-mini tables with eff84f9's generator and today's alike (cause not
isolated); the output must equal one of them.
The faster ray casting is also compared against its dense reference on any machine (below).
"""
from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from crplace_cli.synth import generate as G
from crplace_cli.synth import render as R
from crplace_cli.synth import world as W

FIXTURE = Path(__file__).parent / "data" / "synth_tiny_64x36_sha256.json"


def numpy_fingerprint() -> str:
    """sha256 of numpy's transcendental functions on fixed inputs (differs where their SIMD code does)."""
    x = np.linspace(-40, 40, 4099)
    a = np.abs(x) + 1e-3
    parts = [f(x).tobytes() for f in (np.sin, np.cos, np.tan, np.arctan, np.exp)]
    parts += [np.sqrt(a).tobytes(), np.log10(a).tobytes(), np.arctan2(x, x[::-1]).tobytes(),
              np.exp(x.astype(np.float32)).tobytes(), (np.stack([x, 2 * x], 1) @ np.array([0.3, 0.7])).tobytes()]
    return hashlib.sha256(b"".join(parts)).hexdigest()


def folder_digests(root: Path) -> dict:
    """{folder: [number of files, sha256 over 'name sha256(content)' lines]} of a dataset."""
    lines = defaultdict(list)
    for p in sorted(root.rglob("*")):
        if p.is_file():
            rel = p.relative_to(root)
            lines[str(rel.parent)].append(f"{rel.name} {hashlib.sha256(p.read_bytes()).hexdigest()}\n")
    return {k: [len(v), hashlib.sha256("".join(v).encode()).hexdigest()] for k, v in sorted(lines.items())}


def test_tiny_dataset_is_byte_identical_to_the_frozen_manifest(tmp_path):
    manifests = json.loads(FIXTURE.read_text())["manifests"]
    fp = numpy_fingerprint()
    if fp not in manifests:
        pytest.skip(f"no manifest for this CPU's numpy (fingerprint {fp[:12]}; known: "
                    f"{', '.join(m['cpu'] for m in manifests.values())}); write one with the pre-speed-up generator")
    G.generate(tmp_path / "city", G.SynthOptions(preset="tiny", seed=0, image_size=(64, 36), workers=2))
    got = folder_digests(tmp_path / "city")
    # a fingerprint can hold several manifests ("also"): machines with the same numpy results
    # whose other bytes differed (the fixture's "about"); each was written by eff84f9's generator
    known = [manifests[fp]] + manifests[fp].get("also", [])
    assert any(m["folders"] == got for m in known), (f"synth tiny differs from every manifest of this fingerprint; folders that differ from the first: "
                   f"{sorted(k for k in set(got) | set(known[0]['folders']) if got.get(k) != known[0]['folders'].get(k))}")


def test_sparse_ray_casting_equals_the_dense_reference():
    """Every crossing, wall and texture coordinate, for camera-, LiDAR- and radar-like ray fans among
    buildings, poles and trees (trunk and canopy billboards meet rays at exactly the same distance)."""
    city = W.build_city(W.CityConfig(nx=3, ny=2, landmarks=1, seed=4))
    rng = np.random.default_rng(1)
    ties = 0
    for trial in range(30):
        xy = np.array([rng.uniform(city.xs[0], city.xs[-1]), rng.uniform(city.ys[0], city.ys[-1])])
        ww = W.Walls.concat([city.walls.near(xy, 120), city.cylinders.near(xy, 70).billboards(xy)])
        yaw = rng.uniform(-7, 7)
        ang, k = [(yaw - np.arctan((np.arange(160) + 0.5 - 80) / 120.0), 6),
                  (yaw + (np.arange(180) + 0.5) / 180 * 2 * np.pi - np.pi, 6),
                  (yaw + np.linspace(-np.pi / 3, np.pi / 3, 121), 1)][trial % 3]
        a = R.ray_walls_dense(xy, ang, ww, k, 110.0)
        b = R.ray_walls(xy, ang, ww, k, 110.0)
        fin = np.isfinite(a[0])
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[2], b[2])
        assert np.array_equal(a[1][fin], b[1][fin])
        depth = R.ray_walls_dense(xy, ang, ww, 1, 110.0)[0][:, 0]          # the radar's depth buffer
        assert np.array_equal(R.ray_depth(xy, ang, ww.seg, 110.0), depth)
        assert np.array_equal(R.ray_depth(xy, ang, ww.seg[::-1].copy(), 110.0), depth)   # the walls' order does not matter
        ties += int(np.any(fin[:, 1:] & (a[0][:, 1:] == a[0][:, :-1])))
    assert ties > 0          # the tie path was exercised
