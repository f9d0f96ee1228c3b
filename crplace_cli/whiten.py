"""`crplace whiten`: the PCA-whitening of a trained model's descriptor, fitted on training data.

Not in the paper (NetVLAD's PCA-whitening is the classic form). Trained descriptors hold most of
their variance in a few directions: over the tables' database the camera model's first principal
direction held 38 % of it and ~5 directions the rest that mattered (an untrained fusion: 12 %,
~29), so a distance is decided by few features. Whitening, fitted on the descriptors of the
samples a model trained on (each cache's train and database sets; never val or test), lets the
others count too (issue 9, finding 123). The result is a checkpoint like any other: the
whitening is a buffer of the network (`models.descriptor.Whitening`, model option
`whiten_dims`), so `build-db`, `query` and `eval` need nothing new.
"""
from __future__ import annotations

import dataclasses
import math

from .errors import CRPlaceError

FIT_SETS = ("train", "database")   # what a model trains on (train+database anchors); val/test never


def whiten_checkpoint(checkpoint, caches, output, dims: int = 128, shrink: float = 1.0, device: str = "cpu",
                      batch_size: int = 16, log=print) -> dict:
    """Fit the whitening of `checkpoint`'s descriptor on the FIT_SETS samples of `caches`, write
    the whitened model to `output`; returns a summary (dims kept, samples, the variance the
    first direction held before)."""
    import torch

    import models
    from models.descriptor import fit_whitening, principal_directions
    from models.network import CRPlaceNet

    from .cache import SampleCache, check_images_match
    from .train import encode_tokens

    if dims < 1:
        raise CRPlaceError(f"--dims must be >= 1, not {dims}")
    if not (math.isfinite(shrink) and shrink >= 0):
        raise CRPlaceError(f"--shrink must be a finite number >= 0, not {shrink}")
    model = models.load_checkpoint(checkpoint, map_location="cpu")
    if model.config.whiten_dims:
        raise CRPlaceError(f"{checkpoint}: already whitened (to {model.config.whiten_dims} dims); whiten the checkpoint it came from")
    dev = torch.device(device)
    model.to(dev)
    descs, counts = [], {}
    for path in caches:
        with SampleCache(path) as cache:
            check_images_match(cache, model.config.image_size, model.config.image_fit, who=str(checkpoint))
            tokens = [t for s in FIT_SETS for t in cache.tokens(s)]
            if not tokens:
                raise CRPlaceError(f"{path}: no {' or '.join(FIT_SETS)} samples to fit the whitening on")
            log(f"encoding {len(tokens)} {'+'.join(FIT_SETS)} samples of {path}")
            descs.append(torch.from_numpy(encode_tokens(model, cache, tokens, dev, batch_size)))
            counts[str(path)] = len(tokens)
    x = torch.cat(descs)
    if len(x) < 2:
        raise CRPlaceError(f"{', '.join(map(str, caches))}: {len(x)} sample(s); the whitening needs at least 2")
    pca = principal_directions(x)   # one SVD for the fit and the summary's variance share
    mean, proj = fit_whitening(x, dims, shrink, pca=pca)
    var = pca[1]
    first_share = float(var[0] / var.sum()) if float(var.sum()) > 0 else 0.0
    k = proj.shape[1]
    if k < dims:
        log(f"warning: {len(x)} samples of {x.shape[1]}-dim descriptors give {k} directions, not {dims}")
    whitened = CRPlaceNet(dataclasses.replace(model.config, whiten_dims=k))
    missing, unexpected = whitened.load_state_dict(model.cpu().state_dict(), strict=False)
    assert not unexpected and all(n.startswith("whitening.") for n in missing), (missing, unexpected)
    whitened.whitening.mean.copy_(mean)
    whitened.whitening.proj.copy_(proj)
    extra = {k: v for k, v in (getattr(model, "checkpoint_extra", None) or {}).items()
             if k not in ("optimizer", "scheduler")}   # a last.pt's resume state is not the new model's
    summary = {"checkpoint": str(checkpoint), "output": str(output), "dims": k, "shrink": shrink,
               "descriptor_dim": x.shape[1], "samples": counts, "first_direction_variance_share": round(first_share, 4)}
    extra["whitening"] = summary
    models.save_checkpoint(output, whitened, **extra)
    return summary
