"""Model configuration: one dataclass, three presets.

`paper` is exactly DESIGN §6 (256x704 images, Swin-T, D = 118 depth bins, 128x128x80 BEV,
3 BSF blocks). `small` is a CPU-sized model for the demo, `tiny` is for unit tests.
Any field can be overridden: `build_model(name, preset, **overrides)` or `--set key=value`.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from .errors import ModelError
from .grid import BEVGrid

VARIANTS = ("crplace", "crplace-no-bamg", "bamg-convfuser", "bevfusion-cr", "bevfusion-c", "bevfusion-r", "netvlad-front",
            "autoplace", "vdisco")
AGGREGATORS = ("dft", "gem", "netvlad")
BACKBONES = ("swin_t", "resnet10", "resnet18", "resnet50")


@dataclass
class ModelConfig:
    variant: str = "crplace"
    aggregator: str = "dft"
    # --- camera stream (BEVFusion / LSS) ---
    image_size: tuple = (256, 704)          # model input H, W
    image_fit: str = "crop"                 # how a frame becomes H x W: crop | full (crplace_cli/nuscenes/images.py)
    cameras: int = 6
    backbone: str = "swin_t"                # swin_t | resnet18 | resnet50 | resnet10 (no published weights)
    backbone_weights: str | None = None     # "imagenet" (torchvision's, TORCH_HOME cache) or a state-dict path
    backbone_frozen: bool = False           # never train the image backbone (eval mode, no gradient; not in the paper; crplace demo)
    fpn_channels: int = 256
    feature_stride: int = 8                 # FPN output stride
    dbound: tuple = (1.0, 60.0, 0.5)        # depth bins [lo, hi) step -> D = 118
    context_channels: int = 80
    image_norm: str = "imagenet"            # imagenet (torchvision's mean/std) | instance (each image to zero mean, unit std)
    camera_pool: str = "sum"                # splat: sum (LSS/BEVFusion) | mean (depth-weighted mean per cell)
    camera_z_bins: int = 1                  # height slices of the splat, stacked as channels (1: z collapsed, the paper's)
    camera_bev_cell: float = 0.4            # LSS pooling grid (256x256), then downsampled
    bev_downsample: int = 2                 # camera grid -> fused grid (0.4 m -> 0.8 m)
    camera_downsample: str = "conv"         # conv (BEVFusion's conv / strided conv / conv) | pool (average pool + 1x1 conv)
    half_range: float = 51.2                # BEV covers +-51.2 m in x and y
    bev_channels: int = 80                  # C of F_C, F_R and the fused map
    depth_loss_weight: float = 3.0
    # --- radar stream (PointPillars) ---
    radar_features: int = 8
    pillar_channels: int = 64
    radar_blocks: int = 0                   # residual 3x3 blocks on F_R (0: the paper's; models/radar.py)
    # --- BAMG ---
    bamg_radius_init: float = 0.5           # grid cells
    bamg_temperature: float = 0.25          # soft-mask width (cells), training only
    # --- BSF ---
    bsf_blocks: int = 3
    attn_heads: int = 8
    attn_points: int = 4
    bev_encoder_blocks: int = 0             # residual 3x3 blocks after fusion (0: the paper's CRPlace)
    fusion_residual: bool = False           # fused = F_C + a * fusion(F_C, F_R), a per channel from 0 (not in the paper)
    # per-stream descriptors of F_C and F_R for an auxiliary training loss (not in the paper;
    # models/network.py): none (paper) | shared (the main head) | separate (a head per stream)
    stream_heads: str = "none"
    stream_join: float = 0.0                # > 0: late fusion, descriptor = [d(F_C), w d(F_R)] / sqrt(1 + w^2) of the separate stream heads
    # --- descriptor head (vDiSCO) ---
    polar_rings: int = 40
    polar_sectors: int = 120
    dft_crop: int = 16                      # 16 x 16 -> 256-d
    polar_norm: str = "none"                # none (paper) | center (no DC term)
    polar_supersample: int = 1              # polar samples per sector/ring side, averaged
    dft_channels: int = 1                   # polar maps made by the head's conv (1: the paper's)
    dft_axes: str = "2d"                    # 2d (paper: FFT over rings and sectors) | sector (per ring)
    dft_phase: str = "none"                 # none (paper: |F|) | relative (+ each map's phase relative to their mean) | canonical (spectra turned to their first harmonic's phase)
    # per-camera image descriptor joined to the BEV descriptor (not in the paper; models/descriptor.py
    # CameraGlobalHead): none (paper) | ordered (camera order kept) | cyclic (|DFT| over the cameras)
    camera_global: str = "none"
    camera_global_dim: int = 64             # per camera, after a learned projection of the pooled features (0: none)
    camera_global_weight: float = 1.0       # its share: descriptor = [d_bev, w * d_cam] / sqrt(1 + w^2)
    whiten_dims: int = 0                    # > 0: the descriptor PCA-whitened to this many dims (`crplace whiten`; not in the paper)
    gem_p: float = 3.0
    netvlad_clusters: int = 64
    # --- AutoPlace (variant autoplace, models/autoplace.py) ---
    radar_image_range: float = 100.0        # radar BEV image covers +-100 m ...
    radar_image_cell: float = 1.0           # ... at 1 m/pixel (200 x 200)
    radar_image_value: str = "rcs"          # "rcs" (normalised to [0, 1]) or "occupancy"
    vgg_channels: tuple = (64, 128, 256, 256)
    sequence_length: int = 3                # frames the LSTM sees (1 = no temporal encoder)
    lstm_hidden: int = 9216                 # = descriptor size with the LSTM
    # --- vDiSCO (variant vdisco, models/bev_former.py) ---
    former_layers: int = 6
    former_heights: tuple = (-4.5, -2.17, 0.17, 2.5)  # pillar anchor heights (m, LiDAR z; BEVFormer's)
    former_points: int = 2                  # sampling points per anchor, head and camera
    former_ffn: int = 1024
    extra: dict = field(default_factory=dict)

    @property
    def grid(self) -> BEVGrid:
        """The fused BEV grid (radar pillars, BAMG, BSF, descriptor)."""
        return BEVGrid(self.half_range, self.camera_bev_cell * self.bev_downsample)

    @property
    def camera_grid(self) -> BEVGrid:
        return BEVGrid(self.half_range, self.camera_bev_cell)

    @property
    def depth_bins(self) -> int:
        lo, hi, step = self.dbound
        return int(round((hi - lo) / step))

    def validate(self) -> "ModelConfig":
        _check_types(self)
        if self.variant not in VARIANTS:
            raise ModelError(f"unknown model {self.variant!r}; choose one of {', '.join(VARIANTS)}")
        if self.aggregator not in AGGREGATORS:
            raise ModelError(f"unknown aggregator {self.aggregator!r}; choose one of {', '.join(AGGREGATORS)}")
        if self.backbone not in BACKBONES:
            raise ModelError(f"unknown backbone {self.backbone!r}; choose one of {', '.join(BACKBONES)}")
        if self.image_fit not in ("crop", "full"):
            raise ModelError(f"unknown image_fit {self.image_fit!r}; choose crop or full")
        if self.image_norm not in ("imagenet", "instance"):
            raise ModelError(f"unknown image_norm {self.image_norm!r}; choose imagenet or instance")
        if self.camera_pool not in ("sum", "mean"):
            raise ModelError(f"unknown camera_pool {self.camera_pool!r}; choose sum or mean")
        if self.camera_downsample not in ("conv", "pool"):
            raise ModelError(f"unknown camera_downsample {self.camera_downsample!r}; choose conv or pool")
        if self.stream_heads not in ("none", "shared", "separate"):
            raise ModelError(f"unknown stream_heads {self.stream_heads!r}; choose none, shared or separate")
        if not self.stream_join >= 0:
            raise ModelError(f"stream_join must be >= 0, not {self.stream_join}")
        if self.camera_global not in ("none", "ordered", "cyclic"):
            raise ModelError(f"unknown camera_global {self.camera_global!r}; choose none, ordered or cyclic")
        if self.camera_global != "none" and self.camera_global_weight <= 0:   # (the dim's sign: _check_types)
            raise ModelError("camera_global needs camera_global_weight > 0")
        h, w = self.image_size
        if h % 32 or w % 32:
            raise ModelError(f"image_size {h}x{w} must be multiples of 32")
        n = 2 * self.half_range / self.camera_bev_cell
        if abs(n - round(n)) > 1e-6 or round(n) % self.bev_downsample:
            raise ModelError("half_range / camera_bev_cell must give a whole grid divisible by bev_downsample")
        if self.bev_channels % self.attn_heads:
            raise ModelError(f"bev_channels {self.bev_channels} must be divisible by attn_heads {self.attn_heads}")
        from .autoplace import validate_autoplace

        validate_autoplace(self)
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ModelError(f"unknown config keys: {', '.join(sorted(unknown))}")
        d = {k: _plain(v) for k, v in d.items()}
        for k in ("image_size", "dbound", "vgg_channels", "former_heights"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def replace(self, **overrides) -> "ModelConfig":
        return ModelConfig.from_dict({**self.to_dict(), **overrides}).validate()


# Sizes and counts that must be >= 1 (the other integer fields must be >= 0), and lengths that must be > 0.
_POSITIVE_INTS = {"cameras", "fpn_channels", "feature_stride", "context_channels", "camera_z_bins", "bev_downsample",
                  "bev_channels", "radar_features", "pillar_channels", "attn_heads", "attn_points", "polar_rings",
                  "polar_sectors", "dft_crop", "polar_supersample", "dft_channels", "netvlad_clusters", "sequence_length",
                  "lstm_hidden", "former_layers", "former_points", "former_ffn"}
_POSITIVE_FLOATS = {"camera_bev_cell", "half_range", "bamg_temperature", "radar_image_range", "radar_image_cell", "gem_p"}
_SEQUENCES = {"image_size": (2, int), "dbound": (3, float), "vgg_channels": (4, int), "former_heights": (None, float)}


def _is_number(v) -> bool:
    import math

    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _plain(v):
    """A numpy scalar (np.int64(32), np.float32(0.5), np.bool_) or array as the Python value it
    holds, in lists, tuples and dicts too, so that values from a numpy sweep pass the type checks
    and the JSON of the config."""
    if type(v).__module__ == "numpy" and hasattr(v, "tolist"):
        return v.tolist()           # a scalar or 0-d array -> a number, an array -> a list
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_plain(x) for x in v]
    if isinstance(v, tuple):
        return tuple(_plain(x) for x in v)
    return v


def _check_types(cfg: ModelConfig) -> None:
    """Each field of the type (and sign) its default has, so that a bad `--set key=value` or
    config file is refused with its name rather than failing deep inside the network."""
    for f in dataclasses.fields(cfg):
        v, name = getattr(cfg, f.name), f.name
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        bad = None
        if name in _SEQUENCES:
            n, kind = _SEQUENCES[name]
            ok = isinstance(v, (tuple, list)) and len(v) > 0 and (n is None or len(v) == n) and all(
                _is_number(x) and (kind is float or isinstance(x, int)) for x in v)
            if not ok:
                bad = f"{n or 'one or more'} {'integers' if kind is int else 'numbers'}"
            elif kind is int and min(v) < 1:
                bad = "positive integers"
        elif isinstance(default, bool):
            bad = None if isinstance(v, bool) else "true or false"
        elif isinstance(default, int):
            if not (isinstance(v, int) and not isinstance(v, bool)):
                bad = "an integer"
            elif v < (1 if name in _POSITIVE_INTS else 0):
                bad = "a positive integer" if name in _POSITIVE_INTS else "an integer >= 0"
        elif isinstance(default, float):
            if not _is_number(v):
                bad = "a number"
            elif name in _POSITIVE_FLOATS and v <= 0:
                bad = "a number > 0"
        elif isinstance(default, str) or default is None:     # (None: an optional string, backbone_weights)
            bad = None if isinstance(v, str) or (default is None and v is None) else "a string"
        elif isinstance(default, dict):
            bad = None if isinstance(v, dict) else "a JSON object"
        if bad:
            raise ModelError(f"model option {name}: expected {bad}, got {v!r}")
    lo, hi, step = cfg.dbound
    if not (step > 0 and hi > lo):
        raise ModelError(f"model option dbound: expected [lo, hi, step] with hi > lo and step > 0, got {list(cfg.dbound)}")


PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(),
    # CPU-sized: 3.2 m cells over +-51.2 m (32x32), ResNet-18, 2-m depth bins, 2 BSF blocks; and two
    # choices made on the demo city's validation set (docs/results.md, the closing notes of the
    # learning issue): the polar map is centred before the FFT (no DC term, which held 80 % of
    # |d|^2 and is a global brightness), and two residual BEV blocks run before the head (the
    # radar-only model did not learn without them). 32x32 instead of 64x64 makes a training step
    # 1.7x cheaper on CPU at no loss on validation. The head makes 32 polar maps instead of one and
    # keeps the central 8 x 8 of each spectrum (2048-d): the paper's 80 -> 1 channel bottleneck
    # held validation R@5 near 0.15-0.31 in the first 3 epochs where 8 maps reached 0.39-0.44, and
    # 32 maps led 8 by 7 points of val R@1 on average over epochs 3-8 (best 0.437 vs 0.366), at
    # the same step cost (the head is a 1x1 conv and FFTs of 24 x 60 maps). Each camera image is
    # normalised on its own (image_norm="instance"): the camera-only model's val R@1 averaged 0.171
    # over 8 epochs against 0.102 with the ImageNet norm (its loss left the k x margin plateau),
    # CRPlace's 0.329 against 0.301 (best epoch 0.423 vs 0.437: level), R@5 0.540 against 0.502.
    # Whole frames (image_fit="full"), not BEVFusion's bottom crop: at 64x192 the crop keeps the
    # bottom 55 % of a frame and drops the facades and skyline. The untrained backbone's per-camera
    # mean features told val places apart at R@1 .606 on whole frames against .282 on crops, and
    # crplace trained at the tables' budget validated at a best R@1 of .507 / .493 / .437 on whole
    # frames against .451 / .338 / .408 on crops (seeds 0-2; issue 9, findings 58-59).
    "small": ModelConfig(
        image_size=(64, 192), image_fit="full", backbone="resnet18", fpn_channels=64, dbound=(1.0, 61.0, 2.0),
        context_channels=32, camera_bev_cell=1.6, bev_downsample=2, bev_channels=32,
        pillar_channels=32, bsf_blocks=2, attn_heads=4, attn_points=4, polar_rings=24, polar_sectors=60,
        dft_crop=8, dft_channels=32, netvlad_clusters=16, polar_norm="center", bev_encoder_blocks=2,
        image_norm="instance", vgg_channels=(16, 32, 64, 64), lstm_hidden=256, former_layers=2, former_ffn=128,
    ),
    # Unit tests: 16x16 fused grid, 8 channels, one block.
    "tiny": ModelConfig(
        image_size=(64, 160), backbone="resnet18", fpn_channels=16, dbound=(1.0, 57.0, 7.0),
        context_channels=8, camera_bev_cell=3.2, bev_downsample=2, bev_channels=8,
        pillar_channels=8, bsf_blocks=1, attn_heads=2, attn_points=2, polar_rings=8, polar_sectors=24,
        dft_crop=8, netvlad_clusters=4,
        radar_image_cell=2.0, vgg_channels=(4, 8, 8, 8), sequence_length=2, lstm_hidden=16,
        former_layers=1, former_heights=(-1.0, 1.0), former_ffn=16,
    ),
}


def preset(name: str, **overrides) -> ModelConfig:
    """A copy of preset `name` with `overrides` applied and validated."""
    if name not in PRESETS:
        raise ModelError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name].replace(**overrides)
