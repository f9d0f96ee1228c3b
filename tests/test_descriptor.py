"""Descriptor heads: DFT head rotation invariance + yaw by phase correlation; GeM/NetVLAD are not invariant."""
import math

import pytest
import torch

import models
from models.descriptor import DFTHead, GeMHead, NetVLADHead, estimate_yaw

CFG = models.config_for("crplace", "tiny", polar_sectors=24, polar_rings=8, dft_crop=8)


def _close_deg(got, want, tol=1e-3):
    """Angles equal modulo 360 (so -180 == 180)."""
    diff = (torch.as_tensor(got, dtype=torch.float64) - torch.as_tensor(want, dtype=torch.float64) + 180.0) % 360.0 - 180.0
    assert diff.abs().max() < tol, (got, want)


def _head(cls=DFTHead, seed=0):
    torch.manual_seed(seed)
    return cls(CFG).eval()


def _linear_field(theta: float, n: int, channels: int, seed: int = 0) -> torch.Tensor:
    """A multi-channel BEV a_c + w_c . R(-theta) p (p = cell centre), i.e. the field turned by +theta.

    Bilinear sampling reproduces affine fields exactly, so for theta = 2*pi*m/S the polar map of
    the turned field is exactly the original one rolled by m sectors."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(channels, generator=g, dtype=torch.float64)
    wv = torch.randn(channels, 2, generator=g, dtype=torch.float64)
    c = (torch.arange(n, dtype=torch.float64) + 0.5) / n * 2 - 1
    x, y = torch.meshgrid(c, c, indexing="ij")
    ct, st = math.cos(theta), math.sin(theta)
    xr, yr = ct * x + st * y, -st * x + ct * y  # R(-theta) p
    return (a[:, None, None] + wv[:, 0, None, None] * xr + wv[:, 1, None, None] * yr)[None].float()


def test_rot90_is_exact_invariance_and_yaw():
    head = _head()
    bev = torch.rand(2, CFG.bev_channels, CFG.grid.size, CFG.grid.size)
    with torch.no_grad():
        d0, s0 = head(bev)
        assert d0.shape == (2, CFG.dft_crop ** 2)
        torch.testing.assert_close(d0.norm(dim=1), torch.ones(2))
        for k in (1, 2, 3):
            dk, sk = head(torch.rot90(bev, k, dims=(-2, -1)))
            torch.testing.assert_close(dk, d0, atol=1e-5, rtol=0)
            # content turned +90k degrees -> the ego of sk is headed -90k relative to s0's
            yaw = estimate_yaw(sk, s0)
            assert yaw.shape == (2,) and ((yaw >= -180) & (yaw < 180)).all()
            _close_deg(yaw, torch.full((2,), -90.0 * k))
            _close_deg(estimate_yaw(s0, sk), torch.full((2,), 90.0 * k))


@pytest.mark.parametrize("m", [1, 7, 13])
def test_rotation_by_multiple_of_sector_is_exact_shift(m):
    head = _head()
    theta = 2 * math.pi * m / CFG.polar_sectors
    n = CFG.grid.size
    bev0, bev1 = _linear_field(0.0, n, CFG.bev_channels), _linear_field(theta, n, CFG.bev_channels)
    with torch.no_grad():
        p0, p1 = head.polar_map(bev0), head.polar_map(bev1)
        torch.testing.assert_close(p1, torch.roll(p0, m, dims=-1), atol=1e-5, rtol=0)
        torch.testing.assert_close(head(bev1)[0], head(bev0)[0], atol=1e-5, rtol=0)
        yaw = float(estimate_yaw(p1, p0))
    _close_deg(yaw, -math.degrees(theta))


def test_descriptor_from_any_circular_shift_of_polar_map_is_equal():
    head = _head()
    pm = torch.randn(3, CFG.polar_rings, CFG.polar_sectors)
    d = head.from_polar_map(pm)
    for m in range(CFG.polar_sectors):
        torch.testing.assert_close(head.from_polar_map(torch.roll(pm, m, dims=-1)), d, atol=1e-5, rtol=0)
    # yaw recovery per batch element, numpy input accepted
    shifts = torch.tensor([0, 5, 23])
    rolled = torch.stack([torch.roll(pm[i], int(s), dims=-1) for i, s in enumerate(shifts)])
    got = estimate_yaw(rolled.numpy(), pm.numpy())
    _close_deg(got, -shifts.double() * 360.0 / CFG.polar_sectors)


def test_yaw_subsector_estimate_is_close_for_smooth_signature():
    s = CFG.polar_sectors
    phi = torch.arange(s, dtype=torch.float64) * 2 * math.pi / s
    delta = 0.4 * 2 * math.pi / s  # 0.4 sector
    b = torch.stack([torch.cos(phi) + 0.5 * torch.sin(2 * phi), torch.sin(3 * phi)])
    a = torch.stack([torch.cos(phi - delta) + 0.5 * torch.sin(2 * (phi - delta)), torch.sin(3 * (phi - delta))])
    assert abs(float(estimate_yaw(a, b)) + math.degrees(delta)) < 0.5 * 360 / s


@pytest.mark.parametrize("cls", [GeMHead, NetVLADHead])
def test_gem_and_netvlad_are_not_rotation_invariant(cls):
    dft, other = _head(DFTHead), _head(cls)
    bev = torch.rand(1, CFG.bev_channels, CFG.grid.size, CFG.grid.size)
    rot = torch.rot90(bev, 1, dims=(-2, -1))
    with torch.no_grad():
        d0, d1 = other(bev)[0], other(rot)[0]
        torch.testing.assert_close(d0.norm(dim=1), torch.ones(1))
        assert (d0 - d1).abs().max() > 1e-3  # documented: not invariant
        torch.testing.assert_close(dft(rot)[0], dft(bev)[0], atol=1e-5, rtol=0)  # same input, DFT head is
        # their yaw signature still tracks the rotation
        _close_deg(estimate_yaw(other(rot)[1], other(bev)[1]), -90.0)
    assert "NOT rotation invariant" in models.descriptor.__doc__


def test_gem_p_is_learnable():
    head = _head(GeMHead).train()
    head(torch.rand(2, CFG.bev_channels, 8, 8))[0].sum().backward()
    assert head.p.grad is not None and head.p.grad != 0


def test_centred_polar_map_has_no_dc_term_and_keeps_rot90_invariance():
    torch.manual_seed(4)
    head = DFTHead(CFG.replace(polar_norm="center", polar_supersample=2)).eval()
    bev = torch.rand(2, CFG.bev_channels, CFG.grid.size, CFG.grid.size)
    with torch.no_grad():
        d0, _ = head(bev)
        # the zero frequency sits at (crop // 2, crop // 2) of the centre crop: its value is 0
        dc = d0.view(2, CFG.dft_crop, CFG.dft_crop)[:, CFG.dft_crop // 2, CFG.dft_crop // 2]
        assert dc.abs().max() < 1e-6
        for k in (1, 2, 3):
            torch.testing.assert_close(head(torch.rot90(bev, k, dims=(-2, -1)))[0], d0, atol=1e-5, rtol=0)


def test_centred_head_ignores_global_gain_and_offset_of_the_polar_map_and_the_paper_head_does_not():
    torch.manual_seed(5)
    pm = torch.randn(3, CFG.polar_rings, CFG.polar_sectors)
    centred, paper = DFTHead(CFG.replace(polar_norm="center")).eval(), DFTHead(CFG).eval()
    torch.testing.assert_close(centred.from_polar_map(2.5 * pm + 4.0), centred.from_polar_map(pm), atol=1e-5, rtol=0)
    # gain alone cancels in the L2 normalisation of both; the offset is the DC term of the paper's
    torch.testing.assert_close(paper.from_polar_map(2.5 * pm), paper.from_polar_map(pm), atol=1e-5, rtol=0)
    assert not torch.allclose(paper.from_polar_map(pm + 4.0), paper.from_polar_map(pm), atol=1e-3)


def test_supersampling_averages_finer_polar_samples():
    """s = 2: each polar value is the mean of the 2 x 2 finer samples (a brute-force reference)."""
    from models.descriptor import polar_resample, polar_sampling_grid

    torch.manual_seed(6)
    cfg = CFG.replace(polar_supersample=2)
    head = DFTHead(cfg).eval()
    bev = torch.rand(1, cfg.bev_channels, cfg.grid.size, cfg.grid.size)
    fine = polar_resample(bev, polar_sampling_grid(2 * cfg.polar_rings, 2 * cfg.polar_sectors))
    want = torch.zeros(1, cfg.bev_channels, cfg.polar_rings, cfg.polar_sectors)
    for i in range(cfg.polar_rings):
        for k in range(cfg.polar_sectors):
            want[..., i, k] = fine[..., 2 * i:2 * i + 2, 2 * k:2 * k + 2].mean(dim=(-2, -1))
    with torch.no_grad():
        got = head.conv(torch.nn.functional.pad(want, (1, 1, 0, 0), mode="circular"))[:, 0]
        torch.testing.assert_close(head.polar_map(bev), got, atol=1e-6, rtol=0)
    with pytest.raises(models.ModelError):
        DFTHead(CFG.replace(polar_norm="bogus"))


@pytest.mark.parametrize("axes,channels,phase", [("2d", 3, "none"), ("sector", 1, "none"), ("sector", 3, "none"),
                                                ("2d", 3, "relative"), ("sector", 3, "relative"),
                                                ("2d", 1, "canonical"), ("sector", 1, "canonical"), ("2d", 3, "canonical")])
def test_multi_channel_and_sector_heads_keep_rot90_invariance_and_yaw(axes, channels, phase):
    torch.manual_seed(7)
    cfg = CFG.replace(dft_axes=axes, dft_channels=channels, dft_crop=5, polar_norm="center", dft_phase=phase)
    head = DFTHead(cfg).eval()
    bev = torch.rand(2, cfg.bev_channels, cfg.grid.size, cfg.grid.size)
    per_map = (5 * 5 if axes == "2d" else cfg.polar_rings * 5) * (1 if phase == "none" else 2)
    with torch.no_grad():
        d0, s0 = head(bev)
        assert d0.shape == (2, channels * per_map) == (2, head.dim)
        assert s0.shape == (2, channels * cfg.polar_rings, cfg.polar_sectors)
        torch.testing.assert_close(d0.norm(dim=1), torch.ones(2))
        for k in (1, 2, 3):
            dk, sk = head(torch.rot90(bev, k, dims=(-2, -1)))
            torch.testing.assert_close(dk, d0, atol=1e-5, rtol=0)
            _close_deg(estimate_yaw(sk, s0), torch.full((2,), -90.0 * k))


def test_sector_head_is_one_fft_per_ring_and_channel_and_sees_radial_position():
    """The sector head's descriptor is |FFT over sectors| of each centred map, frequencies 0..crop-1,
    for each channel and ring (a direct reference); unlike the 2-D head it changes when the
    structure moves along the radius (a circular shift along the rings)."""
    torch.manual_seed(8)
    cfg = CFG.replace(dft_axes="sector", dft_channels=2, dft_crop=4, polar_norm="center")
    head = DFTHead(cfg).eval()
    pm = torch.randn(1, 2 * cfg.polar_rings, cfg.polar_sectors, dtype=torch.float64)
    want = []
    for c in range(2):
        m = pm[0, c * cfg.polar_rings:(c + 1) * cfg.polar_rings]
        m = m - m.mean()
        n = torch.arange(cfg.polar_sectors, dtype=torch.float64)
        for i in range(cfg.polar_rings):
            for f in range(4):
                w = torch.exp(-2j * math.pi * f * n / cfg.polar_sectors)
                want.append(float((m[i] * w).sum().abs()) / math.sqrt(cfg.polar_sectors))
    want = torch.tensor(want, dtype=torch.float64)
    torch.testing.assert_close(head.from_polar_map(pm.float())[0].double(), want / want.norm(), atol=1e-5, rtol=0)
    flat = CFG.replace(dft_channels=2, dft_crop=4, polar_norm="center")
    two_d = DFTHead(flat).eval()
    ring_shift = torch.roll(pm.view(1, 2, cfg.polar_rings, -1), 3, dims=2).view_as(pm).float()
    torch.testing.assert_close(two_d.from_polar_map(ring_shift), two_d.from_polar_map(pm.float()), atol=1e-5, rtol=0)
    assert not torch.allclose(head.from_polar_map(ring_shift), head.from_polar_map(pm.float()), atol=1e-3)


@pytest.mark.parametrize("axes", ["2d", "sector"])
def test_relative_phase_sees_how_maps_lie_relative_to_each_other(axes):
    """Turning one map against the other leaves every |F_i| (the paper's descriptor) unchanged,
    but not the relative-phase descriptor; turning both together changes neither."""
    cfg = CFG.replace(dft_axes=axes, dft_channels=2, dft_crop=5, polar_norm="center")
    mag, rel = DFTHead(cfg).eval(), DFTHead(cfg.replace(dft_phase="relative")).eval()
    pm = torch.randn(1, 2, cfg.polar_rings, cfg.polar_sectors)
    apart = torch.stack([pm[:, 0], torch.roll(pm[:, 1], 5, dims=-1)], 1).flatten(1, 2)
    together = torch.roll(pm, 5, dims=-1).flatten(1, 2)
    pm = pm.flatten(1, 2)
    torch.testing.assert_close(mag.from_polar_map(apart), mag.from_polar_map(pm), atol=1e-5, rtol=0)
    assert (rel.from_polar_map(apart) - rel.from_polar_map(pm)).abs().max() > 0.05
    torch.testing.assert_close(rel.from_polar_map(together), rel.from_polar_map(pm), atol=1e-5, rtol=0)
    # its magnitude part: |F_i conj(F_ref)| / |F_ref| = |F_i|, up to the regulariser (where F_ref ~ 0)
    d = rel.from_polar_map(pm).view(1, 2, 2, -1)
    torch.testing.assert_close(torch.linalg.vector_norm(d, dim=1).flatten(1), mag.from_polar_map(pm), atol=5e-3, rtol=0)


@pytest.mark.parametrize("axes", ["2d", "sector"])
def test_canonical_phase_turns_each_spectrum_by_the_first_harmonic_and_sees_a_mirror(axes):
    """dft_phase canonical: each angular frequency v of every map multiplied by exp(-i v phi),
    phi the phase of the first angular harmonic summed over maps and rings (a direct reference
    through angle()); a mirror image along the sectors, which leaves every per-ring |F| as it
    was, changes it; a fractional-free turn by any number of sectors does not."""
    from models.descriptor import canonical_phase, centre_crop, dft_spectrum

    torch.manual_seed(9)
    cfg = CFG.replace(dft_axes=axes, dft_channels=2, dft_crop=5, polar_norm="center", dft_phase="canonical")
    head = DFTHead(cfg).eval()
    pm = torch.randn(1, 2, cfg.polar_rings, cfg.polar_sectors, dtype=torch.float64)
    spec = dft_spectrum(pm - pm.mean(dim=(-2, -1), keepdim=True), axes)
    s = cfg.polar_sectors
    if axes == "2d":
        v = torch.arange(s, dtype=torch.float64) - s // 2
        ref = spec[:, :, cfg.polar_rings // 2, s // 2 + 1].sum()
        want = spec * torch.exp(-1j * v * torch.angle(ref))
        want = want[..., cfg.polar_rings // 2 - 2:cfg.polar_rings // 2 + 3, s // 2 - 2:s // 2 + 3]
    else:
        v = torch.arange(s, dtype=torch.float64)
        ref = spec[..., 1].sum()
        want = (spec * torch.exp(-1j * v * torch.angle(ref)))[..., :5]
    want = torch.cat([want.real, want.imag], 1).flatten(1)
    got = head.from_polar_map(pm.flatten(1, 2).float())
    torch.testing.assert_close(got.double(), want / want.norm(), atol=1e-4, rtol=0)
    # turning commutes with the crop: the uncropped spectrum turned, then cropped, is the cropped one turned
    whole = canonical_phase(spec, axes)
    assert whole.shape == (1, 4, cfg.polar_rings, s)
    cropped = centre_crop(spec, 5) if axes == "2d" else spec[..., :5]
    torch.testing.assert_close(centre_crop(whole, 5) if axes == "2d" else whole[..., :5], canonical_phase(cropped, axes))
    flat = pm.flatten(1, 2).float()
    for k in (1, 7, s // 2):
        torch.testing.assert_close(head.from_polar_map(torch.roll(flat, k, dims=-1)), got, atol=1e-5, rtol=0)
    mirror = torch.flip(flat, dims=(-1,))
    mag = DFTHead(cfg.replace(dft_axes="sector", dft_phase="none")).eval()
    torch.testing.assert_close(mag.from_polar_map(torch.roll(mirror, 1, dims=-1)), mag.from_polar_map(flat), atol=1e-5, rtol=0)
    assert (head.from_polar_map(mirror) - got).abs().max() > 0.05


def test_canonical_phase_gradient_stays_finite_without_a_first_harmonic():
    """A map with no first angular harmonic (R = 0: its orientation undetermined) still gives a
    finite descriptor and finite gradients (the regulariser; angle() would give NaN there)."""
    cfg = CFG.replace(dft_axes="sector", dft_crop=4, dft_phase="canonical")
    head = DFTHead(cfg)
    theta = torch.arange(cfg.polar_sectors) * (2 * math.pi / cfg.polar_sectors)
    pm = (torch.rand(1, cfg.polar_rings, 1) * torch.cos(2 * theta)).requires_grad_(True)
    d = head.from_polar_map(pm)
    (d * torch.randn_like(d)).sum().backward()
    assert torch.isfinite(d).all() and torch.isfinite(pm.grad).all() and pm.grad.abs().sum() > 0


def test_dft_head_options_are_checked():
    for bad in (dict(dft_axes="polar"), dict(dft_channels=0), dict(dft_axes="sector", dft_crop=CFG.polar_sectors),
                dict(dft_phase="absolute"), dict(dft_phase="relative", dft_channels=1),
                dict(dft_phase="canonical", dft_crop=1)):
        with pytest.raises(models.ModelError):
            DFTHead(CFG.replace(**bad))


def _camera_global(mode, cameras=6, dim=5, seed=0):
    from models.descriptor import CameraGlobalHead

    torch.manual_seed(seed)
    cfg = models.config_for("crplace", "tiny", camera_global=mode, camera_global_dim=dim, cameras=cameras)
    return CameraGlobalHead(cfg, in_channels=7).eval()


def test_camera_global_cyclic_is_invariant_to_a_cyclic_shift_of_the_cameras_and_ordered_is_not():
    feats = torch.randn(2 * 6, 7, 2, 3)                    # [B*N, C, h, w], B = 2, N = 6
    shifted = feats.reshape(2, 6, 7, 2, 3).roll(2, dims=1).reshape(12, 7, 2, 3)
    swapped = feats.reshape(2, 6, 7, 2, 3)[:, [1, 0, 2, 3, 4, 5]].reshape(12, 7, 2, 3)
    cyc, ordered = _camera_global("cyclic"), _camera_global("ordered")
    with torch.no_grad():
        d, ds, dw = cyc(feats), cyc(shifted), cyc(swapped)
        o, os_ = ordered(feats), ordered(shifted)
    assert d.shape == (2, 4 * 5) and o.shape == (2, 6 * 5)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(2))
    torch.testing.assert_close(ds, d, atol=1e-5, rtol=0)
    assert (dw - d).abs().max() > 1e-3                     # not orderless: a swap of two cameras shows
    assert (os_ - o).abs().max() > 1e-2
    # ordered is each camera's unit projection of its mean feature, in rig order
    with torch.no_grad():
        per = torch.nn.functional.normalize(ordered.proj(feats.mean(dim=(-2, -1))), dim=-1).reshape(2, -1)
    torch.testing.assert_close(o, per / 6 ** 0.5)


def test_camera_global_standardises_the_projected_features_over_the_batch():
    """A feature offset shared by every image (what makes pooled ReLU features nearly parallel)
    is removed in training; the running statistics it leaves are used at inference."""
    head = _camera_global("ordered").train()
    feats = torch.randn(4 * 6, 7, 2, 3)
    offset = torch.randn(1, 7, 1, 1) * 5
    with torch.no_grad():
        a, b = head(feats), head(feats + offset)
    torch.testing.assert_close(b, a, atol=1e-4, rtol=0)
    assert head.standardise.running_mean.abs().sum() > 0
    head.eval()
    with torch.no_grad():
        x = head.proj(feats.mean(dim=(-2, -1)))
        want = torch.nn.functional.normalize((x - head.standardise.running_mean) / (head.standardise.running_var + 1e-5).sqrt(), dim=-1)
        torch.testing.assert_close(head(feats), want.reshape(4, -1) / 6 ** 0.5)


def test_join_descriptors_is_unit_and_weights_the_camera_part():
    from models.descriptor import join_descriptors

    a = torch.nn.functional.normalize(torch.randn(3, 4), dim=1)
    b = torch.nn.functional.normalize(torch.randn(3, 6), dim=1)
    j = join_descriptors(a, b, 2.0)
    torch.testing.assert_close(j.norm(dim=1), torch.ones(3))
    torch.testing.assert_close(j[:, :4] * 5 ** 0.5, a)
    torch.testing.assert_close(j[:, 4:] * 5 ** 0.5 / 2.0, b)
    # squared distance = (|da|^2 + w^2 |db|^2) / (1 + w^2)
    d2 = (j[0] - j[1]).square().sum()
    torch.testing.assert_close(d2, ((a[0] - a[1]).square().sum() + 4 * (b[0] - b[1]).square().sum()) / 5)


def test_camera_global_dim_0_is_the_standardised_pooled_features_with_nothing_to_train():
    head = _camera_global("ordered", dim=0).train()
    assert head.dim == 6 * 7 and not list(head.parameters())
    feats = torch.rand(3 * 6, 7, 2, 3)
    with torch.no_grad():
        got = head(feats)
    pooled = feats.mean(dim=(-2, -1))
    z = (pooled - pooled.mean(0)) / torch.sqrt(pooled.var(0, unbiased=False) + 1e-5)
    ref = torch.nn.functional.normalize(z, dim=-1).reshape(3, -1) / 6 ** 0.5
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-4)
    with pytest.raises(models.ModelError, match="camera_global_dim: expected an integer >= 0, got -1"):
        models.config_for("crplace", "tiny", camera_global="ordered", camera_global_dim=-1)
