"""Image backbones of the camera stream, built from torchvision (`weights=None`).

Pretrained weights: `backbone_weights="imagenet"` takes torchvision's ImageNet weights of the
backbone (`IMAGENET_WEIGHTS`) through torchvision's weights API, cached as torchvision caches
them (`$TORCH_HOME/hub/checkpoints/<file of the URL>`, TORCH_HOME default ~/.cache/torch); they
are downloaded once when missing. Offline without the file: a one-line error naming the file and
the URL to fetch it from. Any other value is a path to a torchvision state-dict file.

Each backbone returns the feature maps at strides 8, 16 and 32 (NCHW) that the FPN fuses:
ResNet layers 2-4, Swin-T stages 2-4 (the stride-32 stage through torchvision's final norm).
The modules keep torchvision's attribute names, so a torchvision state dict of the same
architecture loads as is (its classification head is ignored): `load_backbone_weights`.
"""
from __future__ import annotations

import contextlib
import os
import sys

import torch
import torchvision
from torch import nn

from .errors import ModelError

# Output channels at strides 8 / 16 / 32.
CHANNELS = {"resnet10": (128, 256, 512), "resnet18": (128, 256, 512), "resnet50": (512, 1024, 2048),
            "swin_t": (192, 384, 768)}
# torchvision's ImageNet weights for `backbone_weights="imagenet"` (torchvision.models.get_weight names).
IMAGENET_WEIGHTS = {"resnet18": "ResNet18_Weights.IMAGENET1K_V1", "resnet50": "ResNet50_Weights.IMAGENET1K_V1",
                    "swin_t": "Swin_T_Weights.IMAGENET1K_V1"}
# torchvision keys we do not use (the classifier).
_IGNORED_PREFIXES = ("fc.", "head.")


def _resnet(name: str) -> nn.Module:
    """torchvision's ResNet `name`; resnet10 is ResNet-18 with one BasicBlock per stage instead of
    two (torchvision's ResNet class, no published weights). On a 2-core AMD EPYC its forward +
    backward of 48 images at 64x192 took 7.3 s against ResNet-18's 12.6 s (1 thread, side by side),
    but trained from scratch as CRPlace's small-preset backbone on the demo city it validated
    worse (mean val R@1 over epochs 2-8 .257 vs .335, seed 0): not used by any preset."""
    if name == "resnet10":
        from torchvision.models.resnet import BasicBlock, ResNet

        return ResNet(BasicBlock, [1, 1, 1, 1])
    return getattr(torchvision.models, name)(weights=None)


class ResNetBackbone(nn.Module):
    """torchvision ResNet without its classifier; returns layer2, layer3, layer4 outputs."""

    def __init__(self, name: str):
        super().__init__()
        net = _resnet(name)
        for key in ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"):
            setattr(self, key, getattr(net, key))
        self.out_channels = CHANNELS[name]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        c2 = self.layer2(self.layer1(x))
        c3 = self.layer3(c2)
        c4 = self.layer4(c3)
        return [c2, c3, c4]

    def blocks(self) -> list[tuple[str, nn.Module]]:
        """The residual blocks (layer1.0 ... layer4.1), the units activation checkpointing
        recomputes one at a time."""
        return [(f"{layer}.{j}", b) for layer in ("layer1", "layer2", "layer3", "layer4")
                for j, b in enumerate(getattr(self, layer))]


class SwinBackbone(nn.Module):
    """torchvision Swin-T without its classifier; returns stages 2, 3, 4 (NHWC -> NCHW)."""

    def __init__(self, name: str = "swin_t"):
        super().__init__()
        net = getattr(torchvision.models, name)(weights=None)
        self.features = net.features
        self.norm = net.norm
        self.out_channels = CHANNELS[name]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        outs = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in (3, 5):
                outs.append(x.permute(0, 3, 1, 2))
        outs.append(self.norm(x).permute(0, 3, 1, 2))
        return outs

    def blocks(self) -> list[tuple[str, nn.Module]]:
        """The patch embedding (features.0), the 12 Swin transformer blocks and the 3 patch
        mergings, in order: the units activation checkpointing recomputes one at a time (one
        stage-1 block of a 6-camera sample at 256x704 holds ~400 MB of activations, the whole
        backbone ~2.4 GB)."""
        units = [("features.0", self.features[0])]
        for i, stage in enumerate(self.features):
            if i == 0:
                continue
            if isinstance(stage, nn.Sequential):
                units += [(f"features.{i}.{j}", b) for j, b in enumerate(stage)]
            else:
                units.append((f"features.{i}", stage))
        return units


def run_backbone(backbone: nn.Module, x: torch.Tensor, frozen: bool = False) -> list[torch.Tensor]:
    """The backbone's feature maps of images `x`. frozen (model option `backbone_frozen`): its
    weights and BatchNorm statistics stay as loaded or initialised (eval mode, no autograd graph),
    every time: `net.train()` puts the module back in training mode on each call."""
    if not frozen:
        return backbone(x)
    backbone.eval()
    with torch.no_grad():
        return backbone(x)


def build_backbone(name: str, weights: str | None = None) -> nn.Module:
    """The backbone `name` (resnet18 / resnet50 / swin_t), with weights from a state-dict file."""
    if name.startswith("resnet"):
        net = ResNetBackbone(name)
    elif name == "swin_t":
        net = SwinBackbone(name)
    else:
        raise ModelError(f"unknown backbone {name!r}; choose one of {', '.join(CHANNELS)}")
    if weights:
        load_backbone_weights(net, imagenet_weights_file(name) if weights == "imagenet" else weights, name)
    return net


def imagenet_weights_path(name: str) -> tuple[str, str]:
    """(cache file, URL) of torchvision's ImageNet weights for backbone `name`."""
    if name not in IMAGENET_WEIGHTS:
        raise ModelError(f"torchvision publishes no ImageNet weights for {name}; train it from scratch or "
                         f"name a state-dict file in backbone_weights")
    url = torchvision.models.get_weight(IMAGENET_WEIGHTS[name]).url
    return os.path.join(torch.hub.get_dir(), "checkpoints", os.path.basename(url)), url


def imagenet_weights_file(name: str) -> str:
    """The cached ImageNet weights file of `name`, fetched through torchvision's weights API
    (`Weights.get_state_dict`, into the TORCH_HOME cache) when missing."""
    path, url = imagenet_weights_path(name)
    if not os.path.exists(path):
        try:   # torch.hub prints "Downloading: ..." on stdout, which carries only data (--json)
            with contextlib.redirect_stdout(sys.stderr):
                torchvision.models.get_weight(IMAGENET_WEIGHTS[name]).get_state_dict(progress=False)
        except Exception as e:  # offline, proxy, HTTP error, disk full
            reason = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise ModelError(f"{path}: ImageNet weights for {name} are not cached and could not be downloaded "
                             f"({reason}); fetch {url} to that path (or set TORCH_HOME)") from None
    return path


def load_backbone_weights(net: nn.Module, path: str, name: str = "backbone") -> None:
    """Load a torchvision state-dict file (e.g. `torch.save(resnet18().state_dict(), path)`).

    Classifier keys are ignored; any missing or wrongly shaped key is a ModelError that names
    the file. The only place in `models/` that reads a file: the user names it in the config.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ModelError(f"{path}: backbone weights file not found") from None
    except Exception as e:  # not a torch file, or pickled objects
        raise ModelError(f"{path}: not a torch state-dict file ({type(e).__name__})") from None
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ModelError(f"{path}: not a state dict of tensors")
    state = {k: v for k, v in state.items() if not k.startswith(_IGNORED_PREFIXES)}
    own = net.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [k for k in own if k in state and state[k].shape != own[k].shape]
    if missing or unexpected or wrong:
        parts = []
        for label, keys in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
            if keys:
                parts.append(f"{len(keys)} {label} (e.g. {keys[0]})")
        raise ModelError(f"{path}: does not fit a torchvision {name} backbone: {'; '.join(parts)}")
    net.load_state_dict(state)
