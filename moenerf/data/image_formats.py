"""One pixel format per dataset: a split whose images disagree in channels or bit depth is
refused, naming the frame, because the reader would treat them differently without a word --
an RGB frame among RGBA ones is read as opaque, so its transparent background turns into
whatever colour its pixels hold there (black on a white-background scene), and a 16-bit gray
frame is read as opaque gray.  ``mixed_images="allow"`` reads each image by its own channels.

A dataset whose every image lacks alpha is accepted as opaque; the summary returned (kept in
``Scene.meta["images"]`` and written to ``results.json``) says so and what the background is.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from moenerf.data.images import ImageReadError, image_header

MIXED_IMAGES = ("refuse", "allow")
_ALPHA_CHANNELS = {2, 4}


class ImageFormatError(ValueError):
    """Images of one dataset in different pixel formats; the message names the frame."""


def _describe(channels: int, pixel_type: str) -> str:
    kind = {1: "gray", 2: "gray+alpha", 3: "RGB", 4: "RGBA"}.get(channels, f"{channels}-channel")
    return f"{kind} {pixel_type}"


def check_image_formats(frames: Iterable[tuple[str, Path]], mixed_images: str = "refuse") -> dict[str, Any]:
    """``frames``: (where, image path) in reading order.  Returns the formats summary."""
    if mixed_images not in MIXED_IMAGES:
        raise ValueError(f"mixed_images must be one of {', '.join(MIXED_IMAGES)}, got {mixed_images!r}")
    first: tuple[str, tuple[int, str]] | None = None
    counts: Counter = Counter()
    for where, path in frames:
        try:
            fmt = image_header(path)
        except ImageReadError as e:
            raise ImageFormatError(f"{where}: unreadable image: {e}") from None
        counts[fmt] += 1
        if first is None:
            first = (where, fmt)
        elif fmt != first[1] and mixed_images == "refuse":
            raise ImageFormatError(
                f"{where}: image is {_describe(*fmt)} but {first[0]} is {_describe(*first[1])}; "
                "the images of a dataset must share channels and bit depth (or pass --mixed-images allow "
                "to read each by its own: no alpha means opaque)"
            )
    with_alpha = sum(n for (c, _), n in counts.items() if c in _ALPHA_CHANNELS)
    total = sum(counts.values())
    summary: dict[str, Any] = {"formats": {_describe(*f): n for f, n in counts.items()}}
    if with_alpha == total:
        summary["alpha"] = "straight alpha in every image: composited onto the scene background"
    elif with_alpha == 0:
        summary["alpha"] = ("none: every image is opaque (no alpha channel), so the images' own background is "
                            "part of the scene; the scene background only fills what the field leaves transparent")
    else:
        summary["alpha"] = (f"mixed (--mixed-images allow): {with_alpha} of {total} images have alpha, "
                            "the others are read as opaque")
    return summary
