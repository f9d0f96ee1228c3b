"""BAMG: mask equals brute-force distances, r learns, and the radar BEV stream sees no dynamic points."""
import itertools

import torch

import models
from models.bamg import BAMG, distance_to_occupied, voxelize
from models.grid import BEVGrid
from models.radar import RadarStream


def brute_distance(occ):
    b, nx, ny = occ.shape
    out = torch.full((b, nx, ny), float("inf"))
    for bi in range(b):
        cells = occ[bi].nonzero().tolist()
        for x, y in itertools.product(range(nx), range(ny)):
            for cx, cy in cells:
                out[bi, x, y] = min(out[bi, x, y], ((x - cx) ** 2 + (y - cy) ** 2) ** 0.5)
    return out


def test_distance_transform_equals_brute_force():
    g = torch.Generator().manual_seed(0)
    occ = torch.rand(5, 9, 13, generator=g) < torch.tensor([0.0, 0.01, 0.05, 0.2, 0.9])[:, None, None]
    occ[1] = False
    occ[1, 8, 0] = True  # a single corner cell
    got = distance_to_occupied(occ, chunk=2)
    want = brute_distance(occ)
    assert torch.isinf(got[0]).all() and torch.isinf(want[0]).all()
    torch.testing.assert_close(got[1:], want[1:])


def test_voxelize_drops_outside_points():
    grid = BEVGrid(8.0, 1.0)
    xy = torch.tensor([[0.5, 0.5], [-8.0, 7.99], [8.0, 0.0], [0.0, -9.0]])
    occ = voxelize(xy, torch.tensor([0, 1, 0, 1]), grid, 2)
    assert occ.sum() == 2 and occ[0, 8, 8] and occ[1, 0, 15]


TINY = models.PRESETS["tiny"].replace(cameras=2, image_size=(32, 96))


def _cfg(**kw):
    return models.config_for("crplace", "tiny", **kw)


def test_hard_mask_equals_brute_force_for_several_radii():
    cfg = _cfg()
    bamg = BAMG(cfg).eval()
    grid, n = cfg.grid, cfg.grid.size
    g = torch.Generator().manual_seed(1)
    xy = (torch.rand(9, 2, generator=g) * 2 - 1) * cfg.half_range
    bidx = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1, 1])
    ix, iy, _ = grid.cell_index(xy)
    for r in (0.5, 1.0, 1.5, 2.3):
        with torch.no_grad():
            bamg.radius.fill_(r)
        mask = bamg(xy, bidx, 3)
        assert mask.shape == (3, 1, n, n)
        want = torch.ones(3, 1, n, n)
        for b, x, y in itertools.product(range(3), range(n), range(n)):
            for k in range(len(xy)):
                if bidx[k] == b and ((x - ix[k]) ** 2 + (y - iy[k]) ** 2) ** 0.5 <= r:
                    want[b, 0, x, y] = 0
        torch.testing.assert_close(mask, want)
    assert (mask[2] == 1).all()  # a sample without dynamic points is all background


def _dynamic_example():
    # two dynamic points: their cells, the 4-neighbours and the far field all occur
    return torch.tensor([[1.0, 2.0], [-10.0, 5.0]]), torch.tensor([0, 0])


def test_training_mask_is_the_inference_mask_and_radius_gets_a_gradient():
    cfg = _cfg()
    bamg = BAMG(cfg)
    xy, bidx = _dynamic_example()
    d = bamg.distances(xy, bidx, 1)[:, None]
    for r in (0.0, 0.5, 1.0, 1.7):
        with torch.no_grad():
            bamg.radius.fill_(r)
        train_mask = bamg.train()(xy, bidx, 1)
        hard = bamg.eval()(xy, bidx, 1)
        # every cell, the dynamic cells (d = 0) and their neighbours (d = 1) included
        assert torch.equal(train_mask.detach(), hard)
        assert torch.equal(hard, (d > r).float())
        assert (hard[d == 0] == 0).all() and (hard[torch.isinf(d)] == 1).all()
        bamg.zero_grad()
        bamg.train()(xy, bidx, 1).sum().backward()
        assert bamg.radius.grad is not None and bamg.radius.grad.abs() > 0  # straight-through
        assert bamg.radius.grad < 0  # a larger radius masks more cells: the sum falls


def test_negative_radius_masks_nothing_in_training_and_inference_and_is_projected_back():
    cfg = _cfg()
    net = models.build_model("crplace", cfg)
    bamg = net.bamg
    xy, bidx = _dynamic_example()
    with torch.no_grad():
        bamg.radius.fill_(-0.4)
    d = bamg.distances(xy, bidx, 1)[:, None]
    for mode in (True, False):
        m = bamg.train(mode)(xy, bidx, 1).detach()
        # r is used as max(r, 0): the dynamic cells themselves (d = 0) stay unmasked only at r < 0
        # if the clamp were missing; with it they are masked exactly like at r = 0
        assert torch.equal(m, (d > 0).float())
    models.constrain_parameters(net)
    assert bamg.radius.item() == 0.0


def test_radius_is_not_weight_decayed():
    from crplace_cli.train import TrainConfig, make_optimizer

    net = models.build_model("crplace", _cfg())
    assert models.no_decay_parameters(net) == ["bamg.radius"]
    for name in ("sgd", "adamw"):
        opt = make_optimizer(net, TrainConfig(optimizer=name, weight_decay=0.5))
        groups = [g for g in opt.param_groups if any(p is net.bamg.radius for p in g["params"])]
        assert len(groups) == 1 and groups[0]["weight_decay"] == 0.0 and len(groups[0]["params"]) == 1
        others = [g for g in opt.param_groups if g is not groups[0]]
        assert others and all(g["weight_decay"] == 0.5 for g in others)
    # one decoupled step with zero gradient leaves r where it is and shrinks other weights
    opt = make_optimizer(net, TrainConfig(optimizer="adamw", lr=0.1, weight_decay=0.5))
    before_r, w = net.bamg.radius.item(), net.head.conv.weight.detach().clone()
    for p in net.parameters():
        p.grad = torch.zeros_like(p)
    opt.step()
    assert net.bamg.radius.item() == before_r
    assert net.head.conv.weight.abs().sum() < w.abs().sum()


def test_radar_stream_sees_no_dynamic_points():
    net = models.build_model("crplace", TINY).eval()
    batch = models.example_batch(TINY, batch_size=2, seed=3)
    with torch.no_grad():
        f_r, mask = net.radar_bev(batch), net.background_mask(batch)
        batch.dynamic_points = batch.dynamic_points + 7.0  # move every dynamic point
        f_r2, mask2 = net.radar_bev(batch), net.background_mask(batch)
    torch.testing.assert_close(f_r2, f_r)
    assert not torch.equal(mask, mask2)  # control: BAMG does see them
    # and the radar-only baseline's descriptor ignores them entirely
    rnet = models.build_model("bevfusion-r", TINY).eval()
    with torch.no_grad():
        d1 = rnet(batch)["descriptor"]
        batch.dynamic_points = batch.dynamic_points - 20.0
        torch.testing.assert_close(rnet(batch)["descriptor"], d1)


def test_pillar_features_equal_naive_per_pillar_max():
    cfg = _cfg()
    torch.manual_seed(0)
    rs = RadarStream(cfg).eval()
    with torch.no_grad():
        rs.norm.running_mean.normal_()
        rs.norm.running_var.uniform_(0.5, 2)
    batch = models.example_batch(TINY, batch_size=2, seed=4)
    pts, bidx = batch.radar_points, batch.radar_batch
    pts = torch.cat([pts, torch.tensor([[99.0, 0, 0, 0, 0, 0, 0, 0]])])  # outside: dropped
    bidx = torch.cat([bidx, torch.tensor([0])])
    got = rs(pts, bidx, 2)
    grid, n, c = cfg.grid, cfg.grid.size, cfg.pillar_channels
    ix, iy, inside = grid.cell_index(pts[:, :2])
    pillars = torch.zeros(2, c, n, n)
    with torch.no_grad():
        for b, x, y in set(zip(bidx[inside].tolist(), ix[inside].tolist(), iy[inside].tolist())):
            sel = inside & (bidx == b) & (ix == x) & (iy == y)
            p = pts[sel]
            centre = torch.tensor([(x + 0.5) * grid.cell - grid.half_range, (y + 0.5) * grid.cell - grid.half_range])
            feats = torch.cat([p, p[:, :2] - centre, p[:, :2] - p[:, :2].mean(0)], 1)
            h = torch.relu(rs.norm(rs.linear(feats)))
            pillars[b, :, x, y] = h.max(0).values
        want = rs.project(pillars)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_radar_blocks_spread_a_pillar_to_its_neighbours_and_none_keep_it_in_its_cell():
    """F_R without radar_blocks (the paper's 1x1 projection) is a constant map except in the one
    occupied cell; two residual 3x3 blocks make the 5x5 cells around it differ too."""
    pts = torch.tensor([[0.5, 0.5, 0, 1.0, 0, 0, 0, 0]])
    changed = {}
    for n in (0, 2):
        torch.manual_seed(0)
        rs = RadarStream(_cfg(radar_blocks=n)).eval()
        with torch.no_grad():
            bev = rs(pts, torch.tensor([0]), 1)[0]
            empty = rs(pts[:0], torch.tensor([], dtype=torch.long), 1)[0]
        changed[n] = ((bev - empty).abs().amax(0) > 1e-6).nonzero()
    assert len(changed[0]) == 1
    x, y = changed[0][0].tolist()
    near = changed[2]
    assert len(near) > 9 and int((near - torch.tensor([x, y])).abs().max()) <= 4
