"""Global descriptor heads (paper §III-D, after vDiSCO) and the relative-yaw estimate.

DFT head (the paper's): resample the fused BEV to polar coordinates (rings x sectors, sectors at
angles 2*pi*k/S with the endpoint excluded), apply a 1-channel conv (circular along sectors, zero
padded along rings), take the orthonormal 2-D FFT, its magnitude, shift the zero frequency to the
centre, crop the central `dft_crop` x `dft_crop` block and L2-normalise. A rotation of the BEV by
a multiple of 2*pi/S is an exact circular shift of the polar map along the sector axis (for
multiples of 90 degrees and for fields that bilinear sampling reproduces exactly), which only
changes the FFT's phase: the descriptor is rotation invariant. The phase is what `estimate_yaw`
reads back, by phase correlation of two `yaw_signature`s (the 1-channel polar maps).

GeM (p learnable, init 3) and NetVLAD (`netvlad_clusters`) are the ablation alternatives. They
are NOT rotation invariant: each head first applies a learnable 3x3 conv in Cartesian BEV space,
which is not rotation equivariant, then pools without order (the pooling alone would be invariant
to exact cell permutations such as rot90). Their `yaw_signature` is the parameter-free polar map
of the channel mean of the BEV, so a relative yaw can still be estimated.

Angles: a BEV "rotated by +theta" has its content turned counter-clockwise (from +x towards +y);
`torch.rot90(bev, 1, dims=(-2, -1))` on a [.., NX, NY] map is exactly +90 degrees.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .errors import ModelError


def full_precision(x: torch.Tensor):
    """Context with autocast off, for the descriptor stage (heads, AutoPlace's LSTM), run on
    `x.float()`: under bf16 mixed precision the features before it may be bf16, but a descriptor
    rounded to bf16's 8-bit mantissa loses the small differences retrieval ranks by (a trained
    AutoPlace validated at R@1 .394 in fp32 and .183 with its LSTM in bf16)."""
    return torch.autocast(x.device.type, enabled=False)


def polar_sampling_grid(rings: int, sectors: int) -> torch.Tensor:
    """[1, rings, sectors, 2] grid_sample coordinates of the polar samples on a [NX, NY] map.

    Ring i is at radius (i + 0.5) / rings of the half range, sector k at angle 2*pi*k/S from +x
    towards +y. grid_sample's last dim is (NY, NX) order, i.e. (y, x). When S is a multiple of
    4 the grid is built from its first quadrant by exact 90-degree turns, so that rot90 of the
    map is an exact circular shift by S/4.
    """
    if sectors % 4 == 0:
        q = sectors // 4
        ang = torch.arange(q, dtype=torch.float64) * (2.0 * math.pi / sectors)
        c, s = ang.cos(), ang.sin()
        cos = torch.cat([c, -s, -c, s])
        sin = torch.cat([s, c, -s, -c])
    else:
        ang = torch.arange(sectors, dtype=torch.float64) * (2.0 * math.pi / sectors)
        cos, sin = ang.cos(), ang.sin()
    rho = (torch.arange(rings, dtype=torch.float64) + 0.5) / rings
    x = rho[:, None] * cos[None, :]
    y = rho[:, None] * sin[None, :]
    return torch.stack([y, x], dim=-1)[None].to(torch.float32)


def polar_resample(bev: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """[B, C, NX, NY] -> [B, C, rings, sectors] by bilinear sampling."""
    return F.grid_sample(bev, grid.expand(bev.shape[0], -1, -1, -1).to(bev.dtype), mode="bilinear",
                         padding_mode="zeros", align_corners=False)


def centre_origin(h: int, w: int, size: int) -> tuple[int, int]:
    """(top, left) of the central size x size block of an h x w map (after fftshift the zero
    frequency is at n // 2)."""
    return h // 2 - size // 2, w // 2 - size // 2


def centre_crop(x: torch.Tensor, size: int) -> torch.Tensor:
    """Central size x size block of the last two dims."""
    top, left = centre_origin(*x.shape[-2:], size)
    return x[..., top:top + size, left:left + size]


def dft_spectrum(pm: torch.Tensor, axes: str) -> torch.Tensor:
    """Complex DFT of polar maps [..., rings, S] as the DFT head takes it: "2d" the 2-D DFT with
    the zero frequency centred, "sector" per ring the DFT over the sectors (all S)."""
    if axes == "2d":
        return torch.fft.fftshift(torch.fft.fft2(pm, norm="ortho"), dim=(-2, -1))
    return torch.fft.fft(pm, dim=-1, norm="ortho")


def dft_magnitude(pm: torch.Tensor, axes: str) -> torch.Tensor:
    """|DFT| of polar maps (`dft_spectrum`): the paper's rotation-invariant descriptor."""
    return dft_spectrum(pm, axes).abs()


def relative_phase(spec: torch.Tensor) -> torch.Tensor:
    """Spectra [B, n, ...] of n maps -> F_i * conj(F_ref) / |F_ref| as (real, imag) [B, 2n, ...],
    F_ref the n spectra's mean. A rotation (circular sector shift by k) multiplies every F_i and
    F_ref by the same phase factor exp(-2 pi i v k / S), which cancels here: still exactly
    rotation invariant. |result| = |F_i|, so it holds the magnitude descriptor and in addition
    each map's phase relative to the others, i.e. how the maps' structures lie relative to each
    other, which |F_i| alone discards. The denominator is regularised where F_ref is ~0."""
    ref = spec.mean(1, keepdim=True)
    power = ref.abs().square()
    scale = power.mean(dim=tuple(range(2, ref.dim())), keepdim=True)
    rel = spec * ref.conj() / torch.sqrt(power + 1e-4 * scale + 1e-12)
    return torch.cat([rel.real, rel.imag], 1)


def canonical_phase(spec: torch.Tensor, axes: str) -> torch.Tensor:
    """Spectra [B, n, rings, S'] (`dft_spectrum`, cropped or not) of n polar maps -> (real, imag) [B, 2n, rings, S']
    of the spectra turned to a canonical orientation: every angular frequency v multiplied by
    u^v, u = conj(R) / |R|, where R is the first angular harmonic summed over the maps and rings
    (the phase of the sample's dominant orientation). A rotation by k sectors multiplies F[v] by
    exp(-2 pi i v k / S) and R by exp(-2 pi i k / S), so u^v gains the opposite factor: exactly
    rotation invariant, like |F|, but it keeps every map's phase relative to that one direction,
    i.e. the layout of the structures around the ego (what |F| discards; issue 9, finding 105).
    Where R ~ 0 the orientation is undetermined (the regulariser keeps the gradient bounded)."""
    if axes == "2d":   # fftshifted (and centre-cropped): the zero frequency at index n // 2 on both axes
        ref = spec[:, :, spec.shape[-2] // 2, spec.shape[-1] // 2 + 1].sum(1)
        v = torch.arange(spec.shape[-1], device=spec.device) - spec.shape[-1] // 2
    else:              # per ring: frequencies 0, 1, ... along the last axis
        ref = spec[..., 1].sum(dim=(1, 2))
        v = torch.arange(spec.shape[-1], device=spec.device)
    power = ref.abs().square()
    scale = spec.abs().square().mean(dim=tuple(range(1, spec.dim())))
    u = ref.conj() / torch.sqrt(power + 1e-6 * scale + 1e-12)            # [B], |u| <= 1
    # u^v for integer v (negative v: conj(u)^|v|), by repeated products: no angle(), whose
    # gradient is unbounded where R ~ 0
    vmax = int(v.abs().max())
    powers = [torch.ones_like(u)]
    for _ in range(vmax):
        powers.append(powers[-1] * u)
    pw = torch.stack(powers, -1)                                         # [B, vmax + 1]
    uv = torch.where(v >= 0, pw[:, v.abs()], pw[:, v.abs()].conj())      # [B, S']
    rot = spec * uv[:, None, None, :]
    return torch.cat([rot.real, rot.imag], 1)


POLAR_NORMS = ("none", "center")


def normalise_polar_map(pm: torch.Tensor, mode: str) -> torch.Tensor:
    """Per-map normalisation of polar maps [..., rings, S] before the FFT.

    "none" is the paper's head. "center" removes the map's mean, i.e. the spectrum's DC term: the
    mean is a global brightness that weather and lighting change everywhere, and it dominated
    trained descriptors (about half of |d|^2). The mean is a per-sample scalar, so a circular shift
    of the map (a rotation of the BEV) does not change it: rotation invariance is kept. (Dividing
    by the standard deviation as well would change nothing: the descriptor is L2-normalised, so a
    global gain of the map already cancels.)
    """
    if mode == "none":
        return pm
    return pm - pm.mean(dim=(-2, -1), keepdim=True)


DFT_AXES = ("2d", "sector")
DFT_PHASES = ("none", "relative", "canonical")


class DFTHead(nn.Module):
    """Fused BEV [B, C, NX, NY] -> (descriptor [B, dim], yaw_signature [B, n * rings, S]).

    `cfg.polar_supersample` = s > 1 samples the BEV at s x s as many polar points and averages
    each s x s block: an outer ring's sector is wider than a BEV cell, and a single bilinear
    sample per sector misses most of a sparse (radar) BEV. A rotation by 2*pi/S is then a shift
    by s samples, i.e. still one sector after pooling, so invariance is kept.

    Two generalisations of the paper's head (which is `dft_channels` = 1, `dft_axes` = "2d"),
    both still exactly invariant to circular shifts along the sector axis:
    - `dft_channels` = n: the conv makes n polar maps instead of one, each gets its own spectrum,
      and the n spectra are concatenated (the paper's single channel is a 80 -> 1 bottleneck);
    - `dft_axes` = "sector": a 1-D FFT over the sectors of each ring instead of the 2-D FFT, and
      the magnitudes of the first `dft_crop` angular frequencies of every ring are kept. The 2-D
      magnitude is also invariant to a circular shift along the rings, i.e. it throws away where
      along the radius a structure lies; the per-ring spectrum keeps it.
    - `dft_phase` = "relative" (n > 1): besides each map's magnitude, its phase relative to the
      maps' mean spectrum (`relative_phase`), twice the dimension; the magnitude alone discards
      how the n maps' structures lie relative to each other. Measured on the synthetic demo city
      (crplace, small preset, the demo recipe, seed 0): trained with it, val R@1 .225/.154/.141 at
      epochs 2/4/6 against .310/.282/.324 with |F| alone; not used by any preset.
    - `dft_phase` = "canonical": the complex spectra turned to the orientation of their summed
      first angular harmonic (`canonical_phase`), real and imaginary parts, twice the dimension:
      each map's layout around the ego, which |F| discards, with the rotation still removed.
      Measured (issue 9, finding 137; crplace, the tables' budget, pooled val R@1 over 4 cities,
      253 queries): read off the tables' trained maps .36-.38 against |F|'s .387 and the maps
      flattened (not invariant) .455; trained with it .285 / .324 on seeds 0 / 1 against .387 /
      .332 with |F|; not used by any preset.
    Dimension: n * crop^2 ("2d") or n * rings * crop ("sector"), x 2 with relative or canonical phase. The yaw
    signature stacks the n maps along the ring axis, so `estimate_yaw` reads it unchanged.
    """

    def __init__(self, cfg):
        super().__init__()
        if cfg.dft_crop > min(cfg.polar_rings, cfg.polar_sectors):
            raise ModelError(f"dft_crop {cfg.dft_crop} exceeds polar map {cfg.polar_rings}x{cfg.polar_sectors}")
        if cfg.polar_norm not in POLAR_NORMS:
            raise ModelError(f"unknown polar_norm {cfg.polar_norm!r}; choose one of {', '.join(POLAR_NORMS)}")
        if cfg.dft_axes not in DFT_AXES:
            raise ModelError(f"unknown dft_axes {cfg.dft_axes!r}; choose one of {', '.join(DFT_AXES)}")
        if cfg.dft_channels < 1:
            raise ModelError(f"dft_channels must be >= 1, got {cfg.dft_channels}")
        if cfg.dft_phase not in DFT_PHASES:
            raise ModelError(f"unknown dft_phase {cfg.dft_phase!r}; choose one of {', '.join(DFT_PHASES)}")
        if cfg.dft_phase == "relative" and cfg.dft_channels < 2:
            raise ModelError("dft_phase relative needs dft_channels >= 2 (one map has no phase relative to others)")
        if cfg.dft_phase == "canonical" and cfg.dft_crop < 2:
            raise ModelError("dft_phase canonical needs dft_crop >= 2 (the first angular harmonic sets the orientation)")
        if cfg.dft_axes == "sector" and cfg.dft_crop > cfg.polar_sectors // 2 + 1:
            raise ModelError(f"dft_crop {cfg.dft_crop} exceeds the {cfg.polar_sectors // 2 + 1} distinct angular frequencies")
        self.crop = cfg.dft_crop
        self.norm = cfg.polar_norm
        self.axes = cfg.dft_axes
        self.phase = cfg.dft_phase
        self.channels = int(cfg.dft_channels)
        self.rings = cfg.polar_rings
        self.supersample = int(cfg.polar_supersample)
        if self.supersample < 1:
            raise ModelError(f"polar_supersample must be >= 1, got {cfg.polar_supersample}")
        self.conv = nn.Conv2d(cfg.bev_channels, self.channels, kernel_size=3, padding=(1, 0))
        s = self.supersample
        self.register_buffer("grid", polar_sampling_grid(cfg.polar_rings * s, cfg.polar_sectors * s), persistent=False)

    @property
    def dim(self) -> int:
        per_map = self.crop * self.crop if self.axes == "2d" else self.rings * self.crop
        return self.channels * per_map * (1 if self.phase == "none" else 2)

    def polar_map(self, bev: torch.Tensor) -> torch.Tensor:
        """Polar maps [B, n * rings, S] (n = dft_channels, stacked along the rings); circular
        padding keeps the conv shift-equivariant along the sectors."""
        polar = polar_resample(bev, self.grid)
        if self.supersample > 1:
            polar = F.avg_pool2d(polar, self.supersample)
        return self.conv(F.pad(polar, (1, 1, 0, 0), mode="circular")).flatten(1, 2)

    def from_polar_map(self, pm: torch.Tensor) -> torch.Tensor:
        b, _, s = pm.shape
        pm = pm.float().reshape(b, self.channels, self.rings, s)  # float32: no FFT in bf16 (autocast)
        pm = normalise_polar_map(pm, self.norm)
        spec = dft_spectrum(pm, self.axes)
        spec = centre_crop(spec, self.crop) if self.axes == "2d" else spec[..., :self.crop]
        if self.phase == "relative":
            spec = relative_phase(spec)
        elif self.phase == "canonical":
            spec = canonical_phase(spec, self.axes)
        else:
            spec = spec.abs()
        return F.normalize(spec.flatten(1), dim=1)

    def forward(self, bev: torch.Tensor):
        pm = self.polar_map(bev)
        return self.from_polar_map(pm), pm


def mean_signature(bev: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Yaw signature of the orderless heads: the polar map [B, rings, S] of the BEV's channel mean."""
    return polar_resample(bev.mean(1, keepdim=True), grid)[:, 0]


class GeMHead(nn.Module):
    """3x3 conv + ReLU, generalised-mean pooling over cells (p learnable), L2. Not rotation invariant."""

    def __init__(self, cfg):
        super().__init__()
        c = cfg.bev_channels
        self.proj = nn.Conv2d(c, c, 3, padding=1)
        self.p = nn.Parameter(torch.tensor(float(cfg.gem_p)))
        self.eps = 1e-6
        self.register_buffer("grid", polar_sampling_grid(cfg.polar_rings, cfg.polar_sectors), persistent=False)
        self.dim = c

    def pool(self, x: torch.Tensor) -> torch.Tensor:
        return x.clamp(min=self.eps).pow(self.p).mean(dim=(-2, -1)).pow(1.0 / self.p)

    def forward(self, bev: torch.Tensor):
        d = F.normalize(self.pool(F.relu(self.proj(bev))), dim=1)
        return d, mean_signature(bev, self.grid)


class NetVLAD(nn.Module):
    """NetVLAD over a feature map [B, C, H, W] -> [B, K * C] (intra- then L2-normalised)."""

    def __init__(self, channels: int, clusters: int):
        super().__init__()
        self.assign = nn.Conv2d(channels, clusters, kernel_size=1)
        self.centroids = nn.Parameter(torch.randn(clusters, channels) * 0.1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.normalize(x, dim=1)
        a = self.assign(x).flatten(2).softmax(dim=1)  # [B, K, N]
        feats = x.flatten(2)  # [B, C, N]
        vlad = torch.einsum("bkn,bcn->bkc", a, feats) - a.sum(-1)[..., None] * self.centroids[None]
        return F.normalize(F.normalize(vlad, dim=2).flatten(1), dim=1)


class NetVLADHead(nn.Module):
    """3x3 conv to C channels, NetVLAD with K clusters -> [B, K * C]. Not rotation invariant."""

    def __init__(self, cfg, in_channels: int | None = None):
        super().__init__()
        c = cfg.bev_channels
        self.proj = nn.Conv2d(in_channels or c, c, 3, padding=1)
        self.vlad = NetVLAD(c, cfg.netvlad_clusters)
        self.register_buffer("grid", polar_sampling_grid(cfg.polar_rings, cfg.polar_sectors), persistent=False)
        self.dim = c * cfg.netvlad_clusters

    def forward(self, bev: torch.Tensor, with_signature: bool = True):
        d = self.vlad(self.proj(bev))
        sig = mean_signature(bev, self.grid) if with_signature else None
        return d, sig


class CameraGlobalHead(nn.Module):
    """Per-camera image descriptor (not in the paper): backbone features [B*N, C, h, w] at stride
    32 -> average pool -> learned linear projection to `camera_global_dim` (0: none) -> standardised
    (BatchNorm without affine) -> L2 per camera -> [B, dim]. "ordered" concatenates the N cameras
    in rig order (it knows which camera saw what, so it is not rotation invariant, as the thumbnail
    baseline is not); "cyclic" keeps |DFT| over the camera axis, invariant to a cyclic shift of the
    cameras (a yaw of one camera spacing, about 60 degrees on the nuScenes rig) and to nothing finer.
    Why: on the synthetic city, random ResNet-18 features pooled per camera in rig order score
    val R@1 .606 where the camera BEV after lift-splat scores .27 and the thumbnail .493 (issue 9,
    findings 33 and 35): the BEV path and the polar |DFT| lose what tells places apart.
    """

    def __init__(self, cfg, in_channels: int):
        super().__init__()
        self.mode, self.cameras = cfg.camera_global, int(cfg.cameras)
        # camera_global_dim 0: no projection, the pooled features themselves (with a frozen backbone
        # the camera part then has nothing to train, only its running statistics)
        dim = cfg.camera_global_dim or in_channels
        self.proj = nn.Linear(in_channels, dim) if cfg.camera_global_dim else nn.Identity()
        # standardises every projected feature over the data (running statistics at inference):
        # pooled ReLU features are all positive and nearly parallel, so without it the per-camera
        # unit vectors lie close together and the camera part's distances (mean 0.02 apart with a
        # frozen random backbone) vanish next to the BEV part's in the joined descriptor
        self.standardise = nn.BatchNorm1d(dim, affine=False)
        n = self.cameras // 2 + 1 if self.mode == "cyclic" else self.cameras
        self.dim = n * dim

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        x = self.proj(feats.float().mean(dim=(-2, -1)))                         # [B*N, dim]
        x = F.normalize(self.standardise(x), dim=-1)
        x = x.reshape(-1, self.cameras, x.shape[-1])
        if self.mode == "cyclic":
            x = torch.fft.rfft(x, dim=1, norm="ortho").abs()
        return F.normalize(x.flatten(1), dim=1)


def join_descriptors(bev: torch.Tensor, cam: torch.Tensor, weight: float) -> torch.Tensor:
    """[d_bev, w * d_cam] / sqrt(1 + w^2): unit length again when both parts are, so that the
    squared distance is the BEV's plus w^2 times the camera part's, over 1 + w^2."""
    return torch.cat([bev, weight * cam], 1) / math.sqrt(1.0 + weight * weight)


def principal_directions(desc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PCA of descriptors [N, D] in float64: (mean [D], variance along each principal direction,
    largest first [min(N, D)], the directions as rows [min(N, D), D])."""
    x = desc.double()
    mean = x.mean(0)
    _, s, vt = torch.linalg.svd(x - mean, full_matrices=False)
    return mean, s ** 2 / x.shape[0], vt


def fit_whitening(desc: torch.Tensor, dims: int, shrink: float = 1.0, pca=None) -> tuple[torch.Tensor, torch.Tensor]:
    """PCA whitening fitted on descriptors [N, D], e.g. a map's database (not in the paper; the
    PCA-whitening of NetVLAD and of most retrieval pipelines): (mean [D], projection [D, k]) onto
    the top k = min(dims, N - 1, D) principal directions, each scaled by 1 / sqrt(its variance +
    shrink x the mean variance of the k), so that shrink 0 is full whitening and a larger one keeps
    more of the spectrum's shape. Trained descriptors hold most of their variance in a few
    directions (issue 9); whitening lets the others count in the distance too. `pca`:
    principal_directions(desc), when the caller has it already."""
    k = min(dims, desc.shape[0] - 1, desc.shape[1])
    if k < 1:
        raise ValueError(f"whitening needs at least 2 descriptors, got {desc.shape[0]}")
    mean, var, vt = pca if pca is not None else principal_directions(desc)
    var = var[:k]
    return mean.float(), (vt[:k].T / torch.sqrt(var + shrink * var.mean())).float()


def apply_whitening(desc: torch.Tensor, mean: torch.Tensor, proj: torch.Tensor) -> torch.Tensor:
    """Descriptors [N, D] -> whitened, unit-length [N, k] (fit_whitening's mean and projection)."""
    return F.normalize((desc.float() - mean) @ proj, dim=1)


class Whitening(nn.Module):
    """d -> unit((d - mean) @ proj): a PCA-whitening fitted after training (fit_whitening; `crplace
    whiten`), kept as buffers so that the checkpoint carries it and every command that encodes
    with it (build-db, query, eval) whitens the same way. Starts as the identity's first dims."""

    def __init__(self, dim_in: int, dim_out: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim_in))
        self.register_buffer("proj", torch.eye(dim_in, dim_out))

    def forward(self, d: torch.Tensor) -> torch.Tensor:
        return apply_whitening(d, self.mean, self.proj)


def build_head(cfg) -> nn.Module:
    if cfg.aggregator == "dft":
        return DFTHead(cfg)
    if cfg.aggregator == "gem":
        return GeMHead(cfg)
    if cfg.aggregator == "netvlad":
        return NetVLADHead(cfg)
    raise ModelError(f"unknown aggregator {cfg.aggregator!r}")


def estimate_yaw(sig_a, sig_b) -> torch.Tensor:
    """Heading of sample a relative to sample b (degrees, in [-180, 180)) at the same place.

    sig_a, sig_b: yaw signatures [..., rings, S] (torch or numpy, broadcastable). Phase
    correlation over the sector axis (cross-power spectrum summed over rings, phase only, with
    frequencies weaker than 1e-3 of the strongest damped) finds
    the circular shift s (with parabolic sub-sector refinement) such that a's polar map is b's
    rolled by s sectors, i.e. a's BEV content is b's turned by +s * 360 / S degrees
    (counter-clockwise). Content turning counter-clockwise means the ego turned clockwise, so the
    returned heading is psi = yaw_a - yaw_b = -s * 360 / S. Example: a = rot90(b) -> -90.
    """
    a = torch.as_tensor(np.asarray(sig_a) if not isinstance(sig_a, torch.Tensor) else sig_a).detach().double()
    b = torch.as_tensor(np.asarray(sig_b) if not isinstance(sig_b, torch.Tensor) else sig_b).detach().double()
    s = a.shape[-1]
    cross = (torch.fft.fft(a, dim=-1) * torch.fft.fft(b, dim=-1).conj()).sum(dim=-2)  # [..., S]
    # Phase only (PHAT), but frequencies far below the strongest are damped rather than blown up
    # to unit magnitude, so that numerically empty frequencies do not add noise.
    mag = cross.abs()
    cross = cross / torch.maximum(mag, 1e-3 * mag.amax(dim=-1, keepdim=True)).clamp(min=1e-30)
    corr = torch.fft.ifft(cross, dim=-1).real
    k = corr.argmax(dim=-1, keepdim=True)
    c0 = corr.gather(-1, k)
    cm = corr.gather(-1, (k - 1) % s)
    cp = corr.gather(-1, (k + 1) % s)
    denom = cm - 2.0 * c0 + cp
    delta = torch.where(denom.abs() > 1e-12, 0.5 * (cm - cp) / denom, torch.zeros_like(denom)).clamp(-0.5, 0.5)
    shift = (k.double() + delta)[..., 0]
    psi = -shift * (360.0 / s)
    return (psi + 180.0) % 360.0 - 180.0
