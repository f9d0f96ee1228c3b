"""Pretrained backbones by name (`backbone_weights=imagenet`): the TORCH_HOME cache, the offline
error. Nothing is downloaded: the download function is replaced by one that fails."""
from __future__ import annotations

import os
import urllib.error

import pytest
import torch
import torchvision

import models
from models.backbones import build_backbone, imagenet_weights_path
from models.errors import ModelError


@pytest.fixture
def offline(tmp_path, monkeypatch):
    calls = []

    def no_network(url, dst, *a, **k):
        calls.append(url)
        raise urllib.error.URLError("network is unreachable")

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setattr(torch.hub, "download_url_to_file", no_network)
    return calls


def test_offline_without_cached_file_is_one_line_naming_file_and_url(offline, tmp_path):
    path, url = imagenet_weights_path("resnet18")
    assert path == str(tmp_path / "torch" / "hub" / "checkpoints" / os.path.basename(url))
    assert url.startswith("https://download.pytorch.org/models/resnet18")
    with pytest.raises(ModelError) as e:
        build_backbone("resnet18", "imagenet")
    msg = str(e.value)
    assert "\n" not in msg and path in msg and url in msg
    assert offline == [url]  # it went through torchvision's download, which failed


def test_the_download_message_goes_to_stderr_not_stdout(offline, capsys):
    """torch.hub writes 'Downloading: URL' with sys.stdout.write; stdout carries data only (--json)."""
    with pytest.raises(ModelError):
        build_backbone("resnet18", "imagenet")
    out, err = capsys.readouterr()
    assert out == "" and "Downloading" in err


def test_cached_state_dict_is_loaded(offline):
    path, _ = imagenet_weights_path("resnet18")
    os.makedirs(os.path.dirname(path))
    torch.manual_seed(5)
    ref = torchvision.models.resnet18()
    torch.save(ref.state_dict(), path)
    net = models.build_model("bevfusion-c", preset="tiny", backbone_weights="imagenet")
    got = net.camera.backbone.state_dict()
    want = ref.state_dict()
    assert all(torch.equal(got[k], want[k]) for k in got)
    assert offline == []  # nothing fetched
    other = models.build_model("bevfusion-c", preset="tiny")  # random init differs
    assert not torch.equal(other.camera.backbone.conv1.weight, got["conv1.weight"])


def test_swin_imagenet_keys_fit(offline):
    path, url = imagenet_weights_path("swin_t")
    assert os.path.basename(url) == os.path.basename(path)
    os.makedirs(os.path.dirname(path))
    torch.save(torchvision.models.swin_t().state_dict(), path)
    net = build_backbone("swin_t", "imagenet")
    assert net.out_channels[-1] == 768


def test_a_path_still_works(tmp_path):
    p = tmp_path / "r18.pth"
    ref = torchvision.models.resnet18()
    torch.save(ref.state_dict(), p)
    net = build_backbone("resnet18", str(p))
    assert torch.equal(net.layer4[1].conv2.weight, ref.layer4[1].conv2.weight)


def test_resnet10_is_resnet18_with_one_block_per_stage(tmp_path):
    ten, eighteen = build_backbone("resnet10"), build_backbone("resnet18")
    assert [n for n, _ in ten.blocks()] == ["layer1.0", "layer2.0", "layer3.0", "layer4.0"]
    assert set(ten.state_dict()) < set(eighteen.state_dict())  # the same names, the second blocks gone
    x = torch.randn(1, 3, 64, 192)
    assert [t.shape for t in ten(x)] == [t.shape for t in eighteen(x)]
    with pytest.raises(ModelError, match="no ImageNet weights for resnet10"):
        build_backbone("resnet10", "imagenet")
    # weights a user trained still load by path
    p = tmp_path / "r10.pth"
    torch.save(ten.state_dict(), p)
    again = build_backbone("resnet10", str(p))
    for k, v in ten.state_dict().items():
        assert torch.equal(v, again.state_dict()[k]), k
