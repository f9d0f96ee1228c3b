"""Camera JPEGs at model resolution, with the matching image-augmentation matrix (DESIGN §6).

BEVFusion's test-time transform: resize so that the width becomes 768 for a 704-wide model input
(1600x900 -> 768x432, scale 0.48), then keep the bottom rows and the central columns
(rows 176..432, columns 32..736 -> 256x704). For another model width W the resized width is
W * 768 / 704, so the same proportions hold; sizes are truncated to integers as BEVFusion does.

`fit="full"` instead resizes the whole frame to the model size (x and y scaled apart, nothing
cropped). At the small preset's 64x192 the crop keeps only the bottom 55 % of each frame, where a
whole-frame thumbnail sees the facades and skyline; the geometry stays exact because the camera
lift inverts the full 3x3 `img_aug`.
"""
from __future__ import annotations

import io

import numpy as np
from PIL import Image

from crplace_cli.errors import CRPlaceError
from crplace_cli.nuscenes._files import read_bytes

RESIZED_WIDTH_PER_MODEL_WIDTH = 768 / 704
IMAGE_FITS = ("crop", "full")


def resize_crop_params(src_hw, out_hw=(256, 704), fit: str = "crop") -> tuple[tuple[float, float], tuple[int, int], tuple[int, int]]:
    """((scale x, scale y), resized (h, w), crop offset (top, left)) for a source of size src_hw."""
    src_h, src_w = src_hw
    out_h, out_w = out_hw
    if fit == "full":
        return (out_w / src_w, out_h / src_h), (out_h, out_w), (0, 0)
    if fit != "crop":
        raise CRPlaceError(f"image fit {fit!r}: expected one of {', '.join(IMAGE_FITS)}")
    scale = out_w * RESIZED_WIDTH_PER_MODEL_WIDTH / src_w
    new_w, new_h = int(src_w * scale), int(src_h * scale)
    top = new_h - out_h                  # bottom crop
    left = int(max(0, new_w - out_w) / 2)  # central crop
    return (scale, scale), (new_h, new_w), (top, left)


def img_aug_matrix(src_hw, out_hw=(256, 704), fit: str = "crop") -> np.ndarray:
    """3x3 homogeneous map from a source pixel (u, v) to the model-input pixel (resize, then crop)."""
    (sx, sy), _, (top, left) = resize_crop_params(src_hw, out_hw, fit)
    return np.array([[sx, 0.0, -left], [0.0, sy, -top], [0.0, 0.0, 1.0]])


def resize_crop(img: Image.Image, out_hw=(256, 704), src_hw=None, fit: str = "crop") -> tuple[np.ndarray, np.ndarray]:
    """(uint8 HxWx3 array at out_hw, img_aug 3x3) of a PIL image.

    `src_hw`: the size of the original image when `img` was decoded smaller (JPEG draft mode)."""
    src_hw = src_hw or (img.height, img.width)
    _, (new_h, new_w), (top, left) = resize_crop_params(src_hw, out_hw, fit)
    out_h, out_w = out_hw
    img = img.convert("RGB").resize((new_w, new_h), Image.BICUBIC)
    img = img.crop((left, top, left + out_w, top + out_h))   # outside the image is padded with black
    return np.asarray(img, dtype=np.uint8).copy(), img_aug_matrix(src_hw, out_hw, fit)


def load_camera_image(path, out_hw=(256, 704), fit: str = "crop") -> tuple[np.ndarray, np.ndarray]:
    """Load a camera JPEG and bring it to model resolution: (uint8 HxWx3, img_aug 3x3)."""
    buf = read_bytes(path)
    try:
        img = Image.open(io.BytesIO(buf))
        src_hw = (img.height, img.width)
        _, (new_h, new_w), _ = resize_crop_params(src_hw, out_hw, fit)
        # JPEG draft mode: the decoder scales by 1/2, 1/4 or 1/8 in the DCT while staying at least
        # as large as the resize target; 1600x900 -> 768x432 decodes at 800x450, ~3x faster.
        img.draft("RGB", (new_w, new_h))
        img.load()
    except Exception as e:  # PIL raises several types for broken files
        raise CRPlaceError(f"{path}: not a readable image ({type(e).__name__}: {e})") from None
    return resize_crop(img, out_hw, src_hw, fit)


def encode_jpeg(image, quality: int = 90) -> bytes:
    """JPEG bytes of a uint8 HxWx3 array (or a PIL image)."""
    img = image if isinstance(image, Image.Image) else Image.fromarray(np.asarray(image, dtype=np.uint8))
    out = io.BytesIO()
    img.convert("RGB").save(out, format="JPEG", quality=quality)
    return out.getvalue()
