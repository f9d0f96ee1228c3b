"""Checkpoints: weights + the model config that built them (+ caller extras), written atomically.

File layout (a `torch.save` dict): {"format": "crplace-checkpoint", "version": 1,
"config": ModelConfig.to_dict(), "state_dict": ..., "extra": {...}}. `load_checkpoint`
rebuilds the model from the embedded config, so a checkpoint is self-describing; any file that
is not such a dict, or whose weights do not fit, is a one-line ModelError naming the file.
"""
from __future__ import annotations

import os
import pathlib
import tempfile

import numpy as np
import torch

from .config import ModelConfig
from .errors import ModelError

FORMAT = "crplace-checkpoint"
VERSION = 1
# Fields that change no parameter shape or meaning: not compared when a model is given.
_NON_ARCH_FIELDS = {"backbone_weights", "depth_loss_weight", "extra"}


def _plain(obj):
    """Extras as types `torch.load(weights_only=True)` accepts (paths -> str, numpy -> python/torch)."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(v) for v in obj)
    if isinstance(obj, pathlib.PurePath):
        return str(obj)
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def save_checkpoint(path, model, **extra) -> pathlib.Path:
    """Write `model` (a CRPlaceNet with `.config`) and `extra` to `path` atomically."""
    path = pathlib.Path(path)
    state = {"format": FORMAT, "version": VERSION, "config": model.config.to_dict(),
             "state_dict": model.state_dict(), "extra": _plain(extra)}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".partial", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)   # mkstemp makes 0600: a checkpoint is as readable as the run's other files
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _unreadable_reason(path: pathlib.Path, e: Exception) -> str:
    """Why torch.load failed, in words a user can act on (torch's own text is about its API)."""
    import zipfile

    if path.stat().st_size == 0:
        return "empty file"
    if not zipfile.is_zipfile(path):
        return "not a torch file: truncated, or another format"
    if "weights only load failed" in str(e).lower():
        return "corrupted, or holds Python objects besides tensors (not loaded, for safety)"
    msg = " ".join(str(e).split()) or type(e).__name__
    return f"corrupted torch file: {msg[:160]}"


def read_checkpoint(path, map_location="cpu") -> dict:
    """The raw checkpoint dict, validated; ModelError if unreadable or not a crplace checkpoint."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # corrupt, truncated, not a torch file, unsafe pickle
        raise ModelError(f"{path}: not a readable crplace checkpoint ({_unreadable_reason(path, e)})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT or "config" not in state or "state_dict" not in state:
        raise ModelError(f"{path}: not a crplace checkpoint (no format/config/state_dict)")
    if state.get("version", 0) > VERSION:
        raise ModelError(f"{path}: checkpoint version {state['version']} is newer than this tool's {VERSION}")
    return state


def _config_of(path, state) -> ModelConfig:
    try:
        return ModelConfig.from_dict(state["config"]).validate()
    except (ModelError, TypeError, ValueError) as e:
        raise ModelError(f"{path}: bad embedded model config: {e}") from None


def load_checkpoint(path, map_location="cpu", model=None, variant: str | None = None):
    """Model with `.config` (and `.checkpoint_extra`) from a checkpoint file.

    `variant`: the model name the caller expects (ModelError if the checkpoint is another).
    `model`: an already built model to load into (ModelError if its config differs in any
    architecture field, or the weights do not fit). Without `model`, one is built from the
    embedded config (the backbone-weights file it names is not read again).
    """
    from .network import CRPlaceNet

    state = read_checkpoint(path, map_location)
    cfg = _config_of(path, state)
    if variant is not None and variant != cfg.variant:
        raise ModelError(f"{path}: checkpoint is a {cfg.variant!r} model, not {variant!r}")
    if model is not None:
        mine, theirs = model.config.to_dict(), cfg.to_dict()
        diff = sorted(k for k in mine if k not in _NON_ARCH_FIELDS and mine[k] != theirs.get(k))
        if diff:
            shown = ", ".join(f"{k}={theirs.get(k)!r} (model: {mine[k]!r})" for k in diff[:4])
            raise ModelError(f"{path}: checkpoint does not fit the requested model: {shown}")
    else:
        model = CRPlaceNet(cfg.replace(backbone_weights=None))
        model.config = cfg
    try:
        model.load_state_dict(state["state_dict"], strict=True)
    except (RuntimeError, KeyError, TypeError) as e:
        first = " ".join(str(e).split())[:300]
        raise ModelError(f"{path}: weights do not fit a {cfg.variant!r} model: {first}") from None
    model.checkpoint_extra = state.get("extra", {})
    return model.to(map_location) if isinstance(map_location, (str, torch.device)) else model
