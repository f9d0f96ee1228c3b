"""crplace_cli.viz: the training-curve figures (RUN/curves.png, the variants' learning curves)
and `crplace show` on a cache and on a dataroot."""
from __future__ import annotations

import csv
import os

import numpy as np
import pytest
from PIL import Image

from crplace_cli import viz


def _history(n=3):
    return [{"epoch": e, "loss": 1.0 / e, "lr": 1e-3 * 0.5 ** (e // 2), "val_r1": 0.1 * e, "val_r5": 0.2 * e,
             "val_r10": 0.25 * e, "seconds": 1.5} for e in range(1, n + 1)]


def _png(path) -> tuple[int, int]:
    with Image.open(path) as im:
        assert im.format == "PNG"
        im.load()
        return im.size


def test_training_curves_png_from_rows_and_from_metrics_csv(tmp_path):
    p = viz.plot_training_curves(_history(), tmp_path / "run" / "curves.png")
    w, h = _png(p)
    assert w > 300 and h > 200
    # rows read back from metrics.csv are strings, with empty cells where a value is missing
    with open(tmp_path / "m.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(_history()[0]))
        wr.writeheader()
        wr.writerows(_history())
    rows = list(csv.DictReader(open(tmp_path / "m.csv")))
    rows[0]["val_r5"] = ""
    _png(viz.plot_training_curves(rows, tmp_path / "c2.png"))
    assert sorted(os.listdir(tmp_path / "run")) == ["curves.png"]  # no temporary file left


def test_training_curves_draw_the_values(tmp_path, monkeypatch):
    """The lines carry exactly the history's numbers (recall in per cent)."""
    seen = {}
    real = viz.save_figure

    def grab(fig, path):
        for ax in fig.axes:
            for line in ax.get_lines():
                seen[(ax.get_ylabel(), line.get_label())] = np.asarray(line.get_ydata(), float)
        return real(fig, path)

    monkeypatch.setattr(viz, "save_figure", grab)
    h = _history(4)
    viz.plot_training_curves(h, tmp_path / "c.png")
    np.testing.assert_allclose(seen[("training loss", "loss")], [r["loss"] for r in h])
    np.testing.assert_allclose(seen[("learning rate", "lr")], [r["lr"] for r in h])
    np.testing.assert_allclose(seen[("validation recall [%]", "R@10")], [100 * r["val_r10"] for r in h])
    seen.clear()
    viz.plot_learning_curves({"a": h, "b": h[:2]}, tmp_path / "l.png")
    np.testing.assert_allclose(seen[("validation R@1 [%]", "b")], [100 * r["val_r1"] for r in h[:2]])
    np.testing.assert_allclose(seen[("training loss", "a")], [r["loss"] for r in h])
    _png(tmp_path / "l.png")


def test_learning_curves_of_many_variants_are_all_distinguishable(tmp_path, monkeypatch):
    """13 variants (the tables have 12): no two lines share colour and line style."""
    seen = []
    real = viz.save_figure

    def grab(fig, path):
        seen.extend((l.get_color(), l.get_linestyle()) for l in fig.axes[1].get_lines())
        return real(fig, path)

    monkeypatch.setattr(viz, "save_figure", grab)
    viz.plot_learning_curves({f"v{i}": _history(2) for i in range(13)}, tmp_path / "l.png")
    assert len(seen) == 13 and len(set(seen)) == 13


def test_interrupted_plot_leaves_no_file(tmp_path, monkeypatch):
    import matplotlib.figure

    def boom(self, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", boom)
    with pytest.raises(KeyboardInterrupt):
        viz.plot_training_curves(_history(), tmp_path / "curves.png")
    assert os.listdir(tmp_path) == []


def test_train_keeps_curves_png_each_epoch(tmp_path, monkeypatch):
    """`crplace train` rewrites RUN/curves.png after every epoch from the metrics.csv rows."""
    from test_train import SCENES, _cfg
    from conftest_split import make_dataset
    from crplace_cli.preprocess import PreprocessConfig, preprocess
    from crplace_cli.train import train

    make_dataset(tmp_path / "nus", scenes=SCENES, lidar_points=50)
    preprocess(tmp_path / "nus", ["v1.0-mini"], tmp_path / "c", PreprocessConfig(sweeps=1, image_size=(64, 160)))
    calls = []
    real = viz.plot_training_curves
    monkeypatch.setattr(viz, "plot_training_curves", lambda h, p: calls.append([dict(r) for r in h]) or real(h, p))
    train(tmp_path / "c", tmp_path / "run", _cfg(epochs=2))
    assert [len(h) for h in calls] == [1, 2]
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert [float(r["loss"]) for r in rows] == pytest.approx([h["loss"] for h in calls[-1]], rel=1e-6)
    _png(tmp_path / "run" / "curves.png")


# --------------------------------------------------------------------------- crplace show

from test_cmd_db import encoded, run  # noqa: E402,F401  (fixture: tiny dataroot, its cache, a tiny checkpoint)


def _bottom_scatter(monkeypatch):
    """Capture the radar panel's point sets (static, dynamic) of the next plot_sample."""
    seen = {}
    real = viz.save_figure

    def grab(fig, path):
        for ax in fig.axes:
            if ax.get_title().startswith("radar points"):
                seen["static"], seen["dynamic"] = (np.asarray(c.get_offsets(), float) for c in ax.collections[:2])
            if ax.get_title().startswith("BAMG mask"):
                seen["mask_title"] = ax.get_title()
        return real(fig, path)

    monkeypatch.setattr(viz, "save_figure", grab)
    return seen


def test_show_from_cache_draws_cameras_and_radar_split(encoded, tmp_path, monkeypatch):
    from crplace_cli.cache import SampleCache

    _, cache, _ = encoded
    with SampleCache(cache) as c:
        tok = c.tokens("database")[0]
        radar = c.sample(tok)["radar"]
        f = list(c.radar_fields)
    seen = _bottom_scatter(monkeypatch)
    r = run("show", cache, tok, "-o", tmp_path / "s.png")
    assert r.exit_code == 0, r.output
    w, h = _png(tmp_path / "s.png")
    assert w >= 1000 and h >= 800
    dyn = radar[:, f.index("dynamic")] > 0.5
    xy = radar[:, [f.index("x"), f.index("y")]]
    np.testing.assert_allclose(seen["static"], xy[~dyn], atol=1e-5)
    np.testing.assert_allclose(seen["dynamic"], xy[dyn], atol=1e-5)
    assert len(seen["static"]) and len(seen["dynamic"])
    # a token that is not there, and a source that is not there: one line, no picture
    r = run("show", cache, "nope", "-o", tmp_path / "x.png")
    assert r.exit_code == 1 and "nope" in r.stderr and not (tmp_path / "x.png").exists()
    r = run("show", tmp_path / "missing", tok, "-o", tmp_path / "x.png")
    assert r.exit_code == 1 and "missing" in r.stderr


def test_show_from_dataroot_with_checkpoint_matches_the_cache(encoded, tmp_path, monkeypatch):
    """A dataroot sample is what the cache holds; with a checkpoint the views are the network's:
    the polar map is the one the descriptor is computed from."""
    import torch

    import models
    from crplace_cli.cache import SampleCache
    from crplace_cli.cmd_show import network_views
    from crplace_cli.samples import open_samples

    root, cache, ckpt = encoded
    with SampleCache(cache) as c:
        tok = c.tokens("test")[0]
        ref = c.sample(tok)
        ref_batch = c.batch([tok])
    net = models.load_checkpoint(ckpt).eval()
    ds = open_samples(root, net.config.image_size)
    got = ds.sample(tok)
    np.testing.assert_array_equal(got["images"], ref["images"])
    np.testing.assert_allclose(got["radar"], ref["radar"], atol=1e-6)
    views = network_views(net, ds.batch([tok]), torch.device("cpu"))
    with torch.inference_mode():
        out = net(ref_batch)
        desc = net.head.from_polar_map(torch.as_tensor(views["polar"])[None])
    np.testing.assert_allclose(desc.numpy(), out["descriptor"].numpy(), atol=1e-5)
    np.testing.assert_allclose(views["bev_norm"], torch.linalg.vector_norm(out["bev"][0], dim=0).numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(views["mask"], out["mask"][0, 0].numpy())
    assert views["crop"] == net.config.dft_crop

    seen = _bottom_scatter(monkeypatch)
    r = run("show", root, tok, "-o", tmp_path / "d.png", "--checkpoint", ckpt)
    assert r.exit_code == 0, r.output
    _png(tmp_path / "d.png")
    assert f"{100 * float((views['mask'] < 0.5).mean()):.1f}% masked" in seen["mask_title"]


def test_show_views_of_a_multi_map_head_give_the_descriptor_and_draw(tmp_path):
    """With dft_channels = 3 the views carry all three stacked polar maps (the descriptor is
    computed from them) and the picture draws the first one."""
    import torch

    import models
    from crplace_cli import viz
    from crplace_cli.cmd_show import network_views

    torch.manual_seed(0)
    net = models.build_model("crplace", "tiny", dft_channels=3).eval()
    batch = models.example_batch("tiny", batch_size=1)
    views = network_views(net, batch, torch.device("cpu"))
    assert views["maps"] == 3 and views["polar"].shape == (3 * net.config.polar_rings, net.config.polar_sectors)
    with torch.inference_mode():
        want = net(batch)["descriptor"]
        got = net.head.from_polar_map(torch.as_tensor(views["polar"])[None])
    np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-5)
    images = np.zeros((6, *net.config.image_size, 3), np.uint8)
    out = viz.plot_sample(tmp_path / "m.png", images, np.zeros((0, 2)), np.zeros((0, 2)), "t", views=views)
    assert open(out, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_show_spectrum_block_is_the_descriptor_for_2d_and_sector_heads():
    """The block `crplace show` outlines in the spectrum of the first polar map is, up to the
    L2 norm, the first map's part of the descriptor: for the paper's 2-D head (centred or not) and
    for per-ring sector spectra."""
    import torch

    import models
    from crplace_cli import viz
    from crplace_cli.cmd_show import network_views

    for kw in ({"dft_channels": 3}, {"dft_channels": 2, "dft_axes": "sector", "dft_crop": 5},
               {"dft_channels": 1, "polar_norm": "center"}):
        torch.manual_seed(0)
        net = models.build_model("crplace", "tiny", **kw).eval()
        batch = models.example_batch("tiny", batch_size=1)
        views = network_views(net, batch, torch.device("cpu"))
        rings = net.config.polar_rings
        spec, (top, left, h, w) = viz.polar_spectrum(views["polar"][:rings], views["axes"], views["crop"], views["norm"])
        block = spec[top:top + h, left:left + w].ravel()
        with torch.inference_mode():
            d = net(batch)["descriptor"][0].double().numpy()[: h * w]
        np.testing.assert_allclose(block / np.linalg.norm(block), d / np.linalg.norm(d), atol=1e-5, err_msg=str(kw))


def test_recall_lines_join_the_validated_epochs_only():
    """--val-every 2: the recall line of curves.png runs through epochs 2 and 4, not NaN gaps."""
    from crplace_cli.viz import _col, _validated

    rows = [{"epoch": e, "val_r1": v} for e, v in ((1, ""), (2, "0.25"), (3, ""), (4, "0.5"))]
    ep, y = _validated(_col(rows, "epoch"), _col(rows, "val_r1"))
    assert ep.tolist() == [2.0, 4.0] and y.tolist() == [0.25, 0.5]
