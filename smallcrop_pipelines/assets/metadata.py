"""Metadata helpers shared by the assets: previews and timings a person wants to see in the UI."""

from __future__ import annotations

import base64
import time
from collections.abc import Iterator
from contextlib import contextmanager

import cv2
import dagster as dg
import numpy as np
import pandas as pd

PREVIEW_WIDTH_PX = 360


def preview(image: np.ndarray, *, title: str = "preview") -> dg.MetadataValue:
    """A small JPEG of an (H, W, 3) uint8 RGB or (H, W) float image as Markdown metadata.

    Float images (disparity, depth) are scaled to their 2nd–98th percentile and colour-mapped;
    NaN shows black.
    """
    if image.dtype != np.uint8:
        # scale on the thumbnail's pixels (nearest: NaN stays NaN), not the whole image's
        step = max(1, image.shape[1] // PREVIEW_WIDTH_PX)
        values = image[::step, ::step].astype(np.float32)
        finite = np.isfinite(values)
        if finite.any():
            lo, hi = np.percentile(values[finite], [2, 98])
            scaled = np.clip((values - lo) / max(hi - lo, 1e-9), 0, 1)
        else:
            scaled = np.zeros_like(values)
        grey = np.where(finite, scaled * 255, 0).astype(np.uint8)
        bgr = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)
        bgr[~finite] = 0
    else:
        bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    scale = PREVIEW_WIDTH_PX / bgr.shape[1]
    small = cv2.resize(
        bgr, (PREVIEW_WIDTH_PX, max(1, round(bgr.shape[0] * scale))), interpolation=cv2.INTER_AREA
    )
    ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 80])
    if not ok:  # pragma: no cover - OpenCV always encodes a uint8 image
        return dg.MetadataValue.text("preview unavailable")
    b64 = base64.b64encode(buf.tobytes()).decode("ascii")
    return dg.MetadataValue.md(f"![{title}](data:image/jpeg;base64,{b64})")


@contextmanager
def timed(timings: dict[str, float], name: str) -> Iterator[None]:
    """Record the wall time of a block in ``timings[name]`` (seconds)."""
    start = time.perf_counter()
    try:
        yield
    finally:
        timings[name] = round(time.perf_counter() - start, 4)


def markdown_table(frame, *, digits: int = 3) -> dg.MetadataValue:
    """A small DataFrame as a Markdown table (floats rounded to ``digits``; NULL shown empty)."""
    header = "| " + " | ".join(map(str, frame.columns)) + " |"
    rule = "|" + "---|" * len(frame.columns)

    def cell(value) -> str:
        if value is None or value is pd.NA or (isinstance(value, float) and value != value):
            return ""
        if isinstance(value, float):
            return f"{value:.{digits}f}"
        return str(value)

    rows = ["| " + " | ".join(cell(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return dg.MetadataValue.md("\n".join([header, rule, *rows]))
