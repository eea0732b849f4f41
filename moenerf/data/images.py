"""Image files through OpenImageIO, with *straight* (unassociated) alpha.

OpenImageIO treats in-memory RGBA as premultiplied unless told otherwise: a
default write divides colour by alpha and a default read multiplies it back,
which loses colour where alpha is small and zeroes it where alpha is 0.  Both
directions here set ``oiio:UnassociatedAlpha`` so that what is written is
exactly what is read back, up to the file's quantisation (1/510 for 8-bit PNG).

PNG values are quantised here (round to nearest) rather than by the library, so
the rounding rule is ours and the bytes are reproducible.  PNG clamps to [0, 1];
EXR keeps values outside it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from moenerf.text import one_line

_UNASSOCIATED = "oiio:UnassociatedAlpha"
_PNG_DEPTHS = {8: ("uint8", np.uint8, 255.0), 16: ("uint16", np.uint16, 65535.0)}
_EXR_FORMATS = {16: "half", 32: "float"}


class ImageReadError(ValueError):
    """An image file is missing, unreadable or not an image; the message names the file."""


class ImageWriteError(ValueError):
    """An image could not be written; the message names the file."""


def read_image(path: str | Path) -> np.ndarray:
    """Read an image as float32 [H, W, C] with straight alpha (C is the file's channel count).

    8/16-bit files map to [0, 1]; float files (EXR) keep their values.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"{path}: no such image file")
    config = oiio.ImageSpec()
    config.attribute(_UNASSOCIATED, 1)
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise ImageReadError(f"{path}: cannot open image: {one_line(oiio.geterror())}")
    try:
        pixels = inp.read_image("float")
        if pixels is None:
            raise ImageReadError(f"{path}: cannot read image: {one_line(inp.geterror() or oiio.geterror())}")
    finally:
        inp.close()
    pixels = np.asarray(pixels, dtype=np.float32)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    return np.ascontiguousarray(pixels)


def write_image(path: str | Path, array: np.ndarray, *, bits: int | None = None) -> None:
    """Write float [H, W, C] (C in 1..4, the 4th channel straight alpha) or [H, W] to PNG or EXR.

    bits: PNG 8 (default) or 16; EXR 16 (half, default) or 32 (float).
    """
    path = Path(path)
    arr = np.asarray(array)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or not 1 <= arr.shape[2] <= 4:
        raise ImageWriteError(f"{path}: expected an array [H, W, C] with 1-4 channels, got shape {tuple(arr.shape)}")
    height, width, channels = arr.shape
    suffix = path.suffix.lower()
    if suffix == ".png":
        bits = 8 if bits is None else bits
        if bits not in _PNG_DEPTHS:
            raise ImageWriteError(f"{path}: PNG bit depth must be 8 or 16, got {bits}")
        fmt, dtype, scale = _PNG_DEPTHS[bits]
        data = np.asarray(arr, dtype=np.float64)
        data = np.nan_to_num(data, nan=0.0, posinf=1.0, neginf=0.0)
        data = np.round(np.clip(data, 0.0, 1.0) * scale).astype(dtype)
    elif suffix == ".exr":
        bits = 16 if bits is None else bits
        if bits not in _EXR_FORMATS:
            raise ImageWriteError(f"{path}: EXR bit depth must be 16 or 32, got {bits}")
        fmt = _EXR_FORMATS[bits]
        data = np.asarray(arr, dtype=np.float32)
    else:
        raise ImageWriteError(f"{path}: unsupported image format {suffix!r} (use .png or .exr)")
    spec = oiio.ImageSpec(width, height, channels, fmt)
    if channels in (2, 4):
        spec.alpha_channel = channels - 1
    spec.attribute(_UNASSOCIATED, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise ImageWriteError(f"{path}: cannot create image writer: {one_line(oiio.geterror())}")
    try:
        if not out.open(str(path), spec):
            raise ImageWriteError(f"{path}: cannot open for writing: {one_line(out.geterror())}")
        if not out.write_image(np.ascontiguousarray(data)):
            raise ImageWriteError(f"{path}: write failed: {one_line(out.geterror())}")
    finally:
        out.close()


def image_header(path: str | Path) -> tuple[int, str]:
    """(channel count, pixel type such as "uint8", "uint16", "half") from the file's header,
    without decoding the pixels."""
    path = Path(path)
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ImageReadError(f"{path}: cannot open image: {_one_line(oiio.geterror())}")
    try:
        spec = inp.spec()
        return int(spec.nchannels), str(spec.format)
    finally:
        inp.close()
