"""Non-learned place-recognition baselines: what a trained model has to beat.

- camera: nearest neighbour on small grayscale thumbnails (32x18) of the six full camera frames,
  each thumbnail normalised to zero mean and unit variance, concatenated, L2 distance;
- radar: nearest neighbour on a static-radar occupancy grid: 5 radars x 6 sweeps moved into the key
  frame's ego frame with the ego poses (DESIGN §4), the devkit's default filters, points whose
  compensated speed is below 1 m/s, 2 m cells over +-50 m, 3x3 blurred, L2-normalised, L2 distance;
- random-cnn: nearest neighbour on untrained image features: each full camera frame resized to
  192x64, normalised on its own (as the small preset's `image_norm="instance"`), through a ResNet-18
  at its random initialisation (seed 0, the project's own backbone, eval mode), its stride-32
  features averaged, L2 per camera, the six in rig order. On the demo city this non-learned
  descriptor led the thumbnail on the val queries (R@1 .606 vs .493 on the model's whole-frame
  input) and every model trained at the demo's budget (issue 9, findings 35 and 47-48), so it is
  the bar that says whether training taught the network anything.

All read the dataset itself (not the sample cache), so they see the full frames and every sweep.
`benchmarks/synth_difficulty.py`, `benchmarks/reproduce_tables.py` and `crplace demo` (camera only)
use them.
"""
from __future__ import annotations

import numpy as np

from .nuscenes.geometry import apply
from .nuscenes.pcd import COL, read_radar_pcd
from .preprocess import CAMERAS
from .radar import RADARS

THUMB = (32, 18)
BASELINES = {"camera": "non-learned camera (thumbnail NN)", "radar": "non-learned radar (occupancy NN)",
             "random-cnn": "non-learned camera (random ResNet-18 features NN)"}
RANDOM_CNN_SIZE = (192, 64)      # W x H of each frame for the random-cnn baseline (the small preset's input)
_RANDOM_CNN: dict = {}


def thumbnail(im) -> np.ndarray:
    """One camera's part of the camera descriptor: a PIL image as a THUMB grayscale thumbnail,
    flattened, zero mean and unit variance."""
    from PIL import Image

    a = np.asarray(im.convert("L").resize(THUMB, Image.BILINEAR), np.float32).ravel()
    return (a - a.mean()) / (a.std() + 1e-6)


def camera_descriptor(ds, sample) -> np.ndarray:
    from PIL import Image

    parts = []
    for ch in CAMERAS:
        with Image.open(ds.path(ds.sample_data(sample, ch))) as im:
            im.draft("L", (THUMB[0] * 2, THUMB[1] * 2))
            parts.append(thumbnail(im))
    return np.concatenate(parts)


def cache_camera_descriptor(cache, token) -> np.ndarray:
    """The camera descriptor of a sample's images as a preprocess cache holds them, i.e. the
    model's own input (at the small preset 64x192, cropped or whole frames as the cache's fit
    says) instead of the dataset's full frames."""
    from PIL import Image

    return np.concatenate([thumbnail(Image.fromarray(a)) for a in cache.sample(token, with_radar=False)["images"]])


def radar_descriptor(ds, sample, cell: float = 2.0, half: float = 50.0, n_sweeps: int = 6) -> np.ndarray:
    n = int(2 * half / cell)
    grid = np.zeros((n, n), np.float32)
    key = ds.sample_data(sample, "RADAR_FRONT")
    to_ego = ds.ego_to_global(key, inverse=True)
    for ch in RADARS:
        for sd in ds.sweeps(ds.sample_data(sample, ch), n_sweeps):
            pts = read_radar_pcd(ds.path(sd))
            if not len(pts):
                continue
            static = np.hypot(pts[:, COL["vx_comp"]], pts[:, COL["vy_comp"]]) < 1.0
            xyz = apply(to_ego @ ds.ego_to_global(sd) @ ds.sensor_to_ego(sd), pts[static, :3])
            ij = np.floor((xyz[:, :2] + half) / cell).astype(int)
            ok = (ij >= 0).all(1) & (ij < n).all(1)
            grid[ij[ok, 0], ij[ok, 1]] = 1.0
    # 3x3 box blur (tolerates small offsets), then unit norm
    p = np.pad(grid, 1)
    g = sum(p[i:i + n, j:j + n] for i in range(3) for j in range(3))
    v = g.ravel()
    return v / (np.linalg.norm(v) + 1e-6)


def random_cnn():
    """The random-cnn baseline's network (built once per process): (ResNet-18 with torch's default
    initialisation drawn from seed 0, eval mode; the per-image normalisation)."""
    if not _RANDOM_CNN:
        import torch

        from models.backbones import build_backbone
        from models.camera import ImageNorm

        with torch.random.fork_rng(devices=[]):      # the caller's RNG stream is left as it was
            torch.manual_seed(0)
            _RANDOM_CNN["net"] = build_backbone("resnet18").eval()
        _RANDOM_CNN["norm"] = ImageNorm("instance")
    return _RANDOM_CNN["net"], _RANDOM_CNN["norm"]


def random_cnn_frames(frames) -> np.ndarray:
    """[6 * 512] float32 of six RGB frames (uint8 [H, W, 3], resized to RANDOM_CNN_SIZE where they
    differ): per camera the unit mean of the random ResNet-18's stride-32 features."""
    import torch
    from PIL import Image

    ims = []
    for a in frames:
        im = Image.fromarray(np.asarray(a, np.uint8))
        if im.size != RANDOM_CNN_SIZE:
            im = im.resize(RANDOM_CNN_SIZE, Image.BILINEAR)
        ims.append(np.asarray(im, np.float32) / 255.0)
    net, norm = random_cnn()
    x = torch.from_numpy(np.stack(ims)).permute(0, 3, 1, 2)
    with torch.inference_mode():
        f = net(norm(x))[-1].float().mean(dim=(-2, -1))                     # [6, 512]
    f = torch.nn.functional.normalize(f, dim=1).reshape(-1) / len(frames) ** 0.5
    return f.numpy()


def random_cnn_descriptor(ds, sample) -> np.ndarray:
    """The random-cnn baseline on a sample's six JPEGs (the dataset's full frames)."""
    from PIL import Image

    frames = []
    for ch in CAMERAS:
        with Image.open(ds.path(ds.sample_data(sample, ch))) as im:
            frames.append(np.asarray(im.convert("RGB").resize(RANDOM_CNN_SIZE, Image.BILINEAR)))
    return random_cnn_frames(frames)


def cache_random_cnn_descriptor(cache, token) -> np.ndarray:
    """The random-cnn baseline on a sample's images as a preprocess cache holds them (the model's
    own input), for caches whose dataset is not at hand (benchmarks/multi_city_val.py)."""
    return random_cnn_frames(cache.sample(token, with_radar=False)["images"])


DESCRIPTORS = {"camera": camera_descriptor, "radar": radar_descriptor, "random-cnn": random_cnn_descriptor}


def nearest(q_desc, db_desc) -> np.ndarray:
    """Per query: the index of its nearest database descriptor (L2, expanded form, in the
    descriptors' own dtype)."""
    d = (q_desc ** 2).sum(1)[:, None] - 2 * q_desc @ db_desc.T + (db_desc ** 2).sum(1)[None]
    return np.argmin(d, axis=1)


def hits_at(match, q_xy, db_xy, radius: float = 9.0) -> np.ndarray:
    """Per query: is its matched database sample (index `match[i]`) within `radius` metres?"""
    return np.linalg.norm(q_xy - db_xy[match], axis=1) <= radius


def top1_hits(q_desc, q_xy, db_desc, db_xy, radius: float = 9.0) -> np.ndarray:
    """Per query: is its nearest database descriptor (L2) within `radius` metres?"""
    return hits_at(nearest(q_desc, db_desc), q_xy, db_xy, radius)


def by_condition(hit: np.ndarray, rain: np.ndarray, night: np.ndarray) -> dict:
    """R@1 on all / clear / rain / night queries (None for an empty subset)."""
    clear = ~rain & ~night

    def mean(m):
        return float(hit[m].mean()) if m.any() else None

    return {"all": float(hit.mean()) if len(hit) else None, "clear": mean(clear), "rain": mean(rain), "night": mean(night)}


def score(ds, db_tokens, q_tokens, db_xy, q_xy, q_rain, q_night, which=("camera", "radar")) -> dict:
    """R@1 by condition of each non-learned baseline in `which`, queries `q_tokens` against `db_tokens`."""
    out = {}
    for name in which:
        fn = DESCRIPTORS[name]
        db = np.stack([fn(ds, ds.get("sample", t)) for t in db_tokens])
        q = np.stack([fn(ds, ds.get("sample", t)) for t in q_tokens])
        out[name] = by_condition(top1_hits(q, np.asarray(q_xy), db, np.asarray(db_xy)), np.asarray(q_rain), np.asarray(q_night))
    return out


def score_cache(dataroot, version: str, cache_path, query_set: str = "test", which=("camera",)) -> dict:
    """The baselines on a preprocess cache's split: its database and `query_set` tokens, positions
    and condition flags, with the images and radar read from the dataset at `dataroot`."""
    from .cache import COND_NIGHT, COND_RAIN, SampleCache
    from .nuscenes.tables import open_dataset

    ds = open_dataset(dataroot, version)
    with SampleCache(cache_path) as cache:
        db_tok, q_tok = cache.tokens("database"), cache.tokens(query_set)
        dbm, qm = cache.meta(db_tok), cache.meta(q_tok)
    cond = qm["conditions"]
    return score(ds, db_tok, q_tok, dbm["xy"], qm["xy"], (cond & COND_RAIN) > 0, (cond & COND_NIGHT) > 0, which)
