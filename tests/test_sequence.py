"""Which frames form AutoPlace's sequence, the Batch that carries them, and encoding through it."""
import numpy as np
import torch

import models
from crplace_cli.encode import encode_tokens_to_file
from crplace_cli.sequence import model_batch, previous_frames, scene_positions
from db.rerank import rcs_histogram
from db.store import load

CFG = models.config_for("autoplace", "tiny", sequence_length=3, cameras=1, image_size=(32, 32))


def test_previous_frames_of_interleaved_scenes_and_first_frames():
    # two scenes, rows not in time order; scene B has a gap (a skipped sample is simply absent)
    tokens = ["a2", "b1", "a0", "b9", "a1", "a3", "b0"]
    scenes = ["A", "B", "A", "B", "A", "A", "B"]
    stamps = [20, 100, 0, 900, 10, 30, 50]
    pos = scene_positions(tokens, scenes, stamps)
    got = previous_frames(pos, ["a3", "a2", "a1", "a0", "b9", "b1", "b0"], 2)
    assert got == [["a1", "a2"], ["a0", "a1"], ["a0", "a0"], ["a0", "a0"], ["b0", "b1"], ["b0", "b0"], ["b0", "b0"]]
    assert previous_frames(pos, ["a3"], 0) == [[]]


class FakeCache:
    """What model_batch and encoding read from a SampleCache: sets, meta, batch, image size, path."""

    def __init__(self, n_per_scene=4):
        g = torch.Generator().manual_seed(0)
        self.path, self.image_size = "fake-cache", CFG.image_size
        self.tokens_, self.scene, self.stamp, self.points = [], [], [], {}
        for s in ("S0", "S1"):
            for i in range(n_per_scene):
                t = f"{s}-{i}"
                self.tokens_.append(t)
                self.scene.append(s)
                self.stamp.append(1000 * i)
                p = torch.zeros(5 + 3 * i, len(models.RADAR_FEATURES))
                p[:, :2] = (torch.rand(len(p), 2, generator=g) * 2 - 1) * 90
                p[:, 4] = torch.randn(len(p), generator=g) * 5
                self.points[t] = p
        self.split = {"database": self.tokens_[::-1]}     # set order is not time order

    def meta(self, tokens):
        r = [self.tokens_.index(t) for t in tokens]
        n = len(r)
        return {"poses": np.zeros((n, 7)), "timestamps": np.array([self.stamp[i] for i in r], np.int64),
                "scene_names": [self.scene[i] for i in r], "conditions": np.zeros(n, np.uint8), "xy": np.zeros((n, 2))}

    _decoded = None  # not an in-memory cache (crplace_cli.loader)

    def batch(self, tokens, with_depth=False, needs=None):
        b = models.example_batch(CFG, batch_size=len(tokens))
        b.radar_points = torch.cat([self.points[t] for t in tokens])
        b.radar_batch = torch.cat([torch.full((len(self.points[t]),), i) for i, t in enumerate(tokens)])
        return b


def test_model_batch_carries_the_previous_frames():
    c = FakeCache()
    b = model_batch(c, ["S1-3", "S0-0", "S1-1"], CFG)
    assert b.history_steps == 2
    want = [["S1-1", "S1-2"], ["S0-0", "S0-0"], ["S1-0", "S1-0"]]
    for k, tok in enumerate(t for row in want for t in row):
        torch.testing.assert_close(b.history_points[b.history_index == k], c.points[tok])
    # a model without a sequence gets the plain batch
    plain = model_batch(c, ["S1-3"], models.config_for("bevfusion-r", "tiny"))
    assert plain.history_steps == 0 and plain.history_points is None


def sensitive_autoplace():
    """An untrained AutoPlace whose output depends clearly on its input (zero conv biases: empty
    pixels give zero features instead of a constant that dominates the descriptor)."""
    torch.manual_seed(0)
    net = models.build_model("autoplace", CFG).eval()
    for m in net.modules():
        if isinstance(m, torch.nn.Conv2d):
            torch.nn.init.zeros_(m.bias)
    return net


def test_encoding_uses_the_sequence_and_stores_rcs_histograms(tmp_path):
    net = sensitive_autoplace()
    c = FakeCache()
    tokens = c.split["database"]
    out = encode_tokens_to_file(net, "sha", "ckpt.pt", c, tokens, str(tmp_path / "map.h5"), dataset="fake",
                                device=torch.device("cpu"), batch_size=3)
    m = load(out)
    assert m.sample_tokens.tolist() == tokens
    # reference: each sample's own sequence, built by hand, one sample at a time
    for r, t in enumerate(tokens):
        s, i = t.split("-")
        seq = [f"{s}-{max(0, int(i) - k)}" for k in (2, 1)]
        b = c.batch([t])
        b.history_points = torch.cat([c.points[p] for p in seq])
        b.history_index = torch.cat([torch.full((len(c.points[p]),), j) for j, p in enumerate(seq)])
        b.history_steps = 2
        with torch.no_grad():
            np.testing.assert_allclose(m.descriptors[r], net(b)["descriptor"][0].numpy(), atol=1e-5)
            if i != "0":  # the history matters (without it this sample's descriptor is another)
                assert np.abs(m.descriptors[r] - net(c.batch([t]))["descriptor"][0].numpy()).max() > 1e-3
        np.testing.assert_array_equal(m.rcs_histograms[r], rcs_histogram(c.points[t][:, 4].numpy()))
