"""GradCache and activation checkpointing (crplace_cli/gradcache.py): same gradients as the plain
step, BatchNorm running statistics moved once."""
from __future__ import annotations

import copy

import pytest
import torch

import models
from crplace_cli.gradcache import default_chunk, enable_checkpointing, grad_cache_step, take
from crplace_cli.train import triplet_loss
from models.depth import depth_loss, depth_targets

B = 1  # tuples: 1 query, 1 positive, 2 negatives = 4 samples
K = 2


def _net(variant="crplace", seed=0):
    torch.manual_seed(seed)
    return models.build_model(variant, preset="tiny")


def _loss(d):
    return triplet_loss(d[:B], d[B:2 * B], d[2 * B:].reshape(B, K, -1), margin=2.0)  # every term active


def _depth_term(cfg):
    def term(out, sub):
        return depth_loss(out["depth"].float(), sub.depth, cfg), int((depth_targets(sub.depth, cfg).amax(-1) > 0).sum())
    return term


def _grads(net):
    return {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}


def assert_grads_close(g, g_ref, rel=2e-5):
    """Equal up to float32 summation order: max |diff| <= rel x max |reference| per tensor."""
    assert set(g) == set(g_ref)
    for n in g_ref:
        err, scale = float((g[n] - g_ref[n]).abs().max()), float(g_ref[n].abs().max())
        assert err <= rel * scale + 1e-9, f"{n}: max diff {err:.3g} vs max {scale:.3g}"


def _bn_state(net):
    return {n: b.clone() for n, b in net.named_buffers() if "running" in n or "num_batches" in n}


def _freeze_bn(net):
    """BatchNorm on running statistics; the radar stream's pillar BatchNorm follows its module's mode."""
    for m in net.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()
    net.radar.eval()


@pytest.fixture(scope="module")
def batch():
    return models.example_batch("tiny", batch_size=B * (2 + K), seed=1)


@pytest.mark.parametrize("chunk", [1, 3])
def test_chunked_gradients_equal_unchunked_with_frozen_bn(batch, chunk):
    ref = _net().train()
    _freeze_bn(ref)
    net = copy.deepcopy(ref)
    term = _depth_term(ref.config)
    loss_ref = grad_cache_step(ref, batch, _loss, batch.batch_size, "cpu", term)
    loss = grad_cache_step(net, batch, _loss, chunk, "cpu", term)
    g_ref, g = _grads(ref), _grads(net)
    assert set(g) == set(g_ref) and len(g) > 20
    assert sum(float(v.abs().sum()) for v in g_ref.values()) > 0
    assert loss == pytest.approx(loss_ref, rel=1e-5)
    assert_grads_close(g, g_ref)


def test_chunked_step_replays_the_randomness_of_phase_one(batch):
    """With a random layer in the forward (as Swin-T's stochastic depth), phase 3 draws the masks
    phase 1 drew: the gradients equal those of one graph over the same per-chunk forwards."""
    ref = _net().train()
    _freeze_bn(ref)
    ref.camera.fpn.smooth.append(torch.nn.Dropout(0.5))
    net = copy.deepcopy(ref)
    torch.manual_seed(7)
    d = torch.cat([ref(take(batch, lo, lo + 2))["descriptor"] for lo in (0, 2)])
    _loss(d).backward()
    torch.manual_seed(7)
    grad_cache_step(net, batch, _loss, 2, "cpu")
    assert_grads_close(_grads(net), _grads(ref))


def test_chunked_step_moves_bn_statistics_once_per_chunk(batch):
    """Phase 1 (no graph) must not move BatchNorm statistics: after a chunked step they equal
    those of one plain training forward per chunk."""
    net = _net().train()
    ref = copy.deepcopy(net)
    grad_cache_step(net, batch, _loss, 2, "cpu")
    with torch.no_grad():
        for lo in (0, 2):
            ref(take(batch, lo, lo + 2))
    got, want = _bn_state(net), _bn_state(ref)
    assert got.keys() == want.keys() and got
    for n in want:
        torch.testing.assert_close(got[n], want[n], rtol=0, atol=0, msg=n)


def test_take_gives_the_samples_of_the_full_batch(batch):
    net = _net().eval()
    with torch.no_grad():
        full = net(batch)["descriptor"]
        part = net(take(batch, 1, 3))["descriptor"]
    torch.testing.assert_close(part, full[1:3], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("which", ["backbone", "all"])
def test_checkpointing_gives_the_same_gradients_and_bn_statistics(batch, which):
    ref = _net().train()
    net = copy.deepcopy(ref)
    names = enable_checkpointing(net, which)
    assert [n for n in names if n.startswith("camera.backbone.")] == [f"camera.backbone.layer{i}.{j}" for i in (1, 2, 3, 4) for j in (0, 1)]
    extra = {"camera.fpn", "camera.lift_splat", "bsf.blocks.0"}
    assert extra <= set(names) if which == "all" else not extra & set(names)
    term = _depth_term(ref.config)
    for m in (ref, net):
        grad_cache_step(m, batch, _loss, batch.batch_size, "cpu", term)
    g_ref, g = _grads(ref), _grads(net)
    assert_grads_close(g, g_ref)
    s_ref, s = _bn_state(ref), _bn_state(net)
    for n in s_ref:  # the recomputation in the backward does not update the statistics again
        torch.testing.assert_close(s[n], s_ref[n], rtol=0, atol=0, msg=n)
    assert ref.state_dict().keys() == net.state_dict().keys()


def _saved_bytes(net, batch) -> int:
    """Bytes the autograd graph of one training forward keeps for the backward (parameters aside)."""
    params, seen = {p.untyped_storage().data_ptr() for p in net.parameters()}, {}

    def pack(t):
        st = t.untyped_storage()
        if st.data_ptr() not in params:
            seen[st.data_ptr()] = st.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        net(batch)
    return sum(seen.values())


def test_checkpointed_units_keep_only_their_inputs(batch):
    """Each level of checkpointing keeps less for the backward: "backbone" less than none, "all"
    (adding the FPN, the camera lift-splat and the BSF blocks) less again, and wrapping the
    lift-splat alone on top of "backbone" already keeps less than "backbone"."""
    nets = {w: _net().train() for w in ("none", "backbone", "all", "lift")}
    enable_checkpointing(nets["backbone"], "backbone")
    enable_checkpointing(nets["all"], "all")
    enable_checkpointing(nets["lift"], "backbone")
    from crplace_cli.gradcache import _wrap
    _wrap(nets["lift"].camera, "lift_splat")
    saved = {w: _saved_bytes(n, batch) for w, n in nets.items()}
    assert saved["all"] < saved["backbone"] < saved["none"], saved
    assert saved["lift"] < saved["backbone"], saved


def test_default_chunk():
    assert default_chunk("paper", "cpu", 48) == 12
    assert default_chunk("paper", "cpu", 8) == 8
    assert default_chunk("small", "cpu", 48) == 48


def _stream_net(heads):
    torch.manual_seed(0)
    return models.build_model("crplace", preset="tiny", stream_heads=heads)


@pytest.mark.parametrize("heads", ["shared", "separate"])
def test_stream_loss_adds_the_weighted_loss_of_each_stream(batch, heads):
    """The step's loss is loss(model) + w x (loss(F_C's descriptor) + loss(F_R's)), and a chunked
    step gives the unchunked step's gradients with the stream terms too."""
    ref = _stream_net(heads).train()
    _freeze_bn(ref)
    net, plain = copy.deepcopy(ref), copy.deepcopy(ref)
    with torch.no_grad():
        out = ref(batch)
    assert len(out["stream_descriptors"]) == 2
    want = float(_loss(out["descriptor"]) + 0.5 * sum(_loss(d) for d in out["stream_descriptors"]))
    loss_ref = grad_cache_step(ref, batch, _loss, batch.batch_size, "cpu", stream_weight=0.5)
    loss = grad_cache_step(net, batch, _loss, 1, "cpu", stream_weight=0.5)
    assert loss_ref == pytest.approx(want, rel=1e-5)
    assert loss == pytest.approx(want, rel=1e-5)
    assert_grads_close(_grads(net), _grads(ref), rel=1e-4)  # a head conv sums over every polar cell
    grad_cache_step(plain, batch, _loss, batch.batch_size, "cpu", stream_weight=0.0)
    g0, g = _grads(plain), _grads(ref)
    moved = [n for n in g if n not in g0 or float((g[n] - g0[n]).abs().max()) > 1e-7]
    assert any(n.startswith("radar.") for n in moved) and any(n.startswith("camera.") for n in moved)
    if heads == "separate":
        assert any(n.startswith("stream_head_modules.") for n in moved)


def test_stream_descriptors_only_in_training_mode(batch):
    net = _stream_net("shared").eval()
    with torch.no_grad():
        assert net(batch)["stream_descriptors"] == ()
    with torch.no_grad():
        assert _net().train()(batch)["stream_descriptors"] == ()
