"""Small analytic season tables for the report tests (no Dagster, no files)."""

from __future__ import annotations

import datetime as dt

import pandas as pd

D1, D2, D3 = dt.date(2024, 5, 6), dt.date(2024, 5, 9), dt.date(2024, 5, 13)
SLOPE, INTERCEPT = 1.1, 0.2  # vision = SLOPE * caliper + INTERCEPT, exactly, for every fruit


def caliper_rows(readings: dict[tuple[int, str], list[float | None]], days=(D1, D2, D3)) -> pd.DataFrame:
    """``{(tag_id, fruit): [diameter per day or None]}`` -> rows of ``caliper_measurements``."""
    rows = []
    for (tag_id, fruit), sizes in readings.items():
        for day, size in zip(days, sizes, strict=False):
            if size is not None:
                rows.append(
                    {"source": "caliper", "track_id": f"{tag_id}/{fruit}", "tag_id": tag_id, "fruit": fruit,
                     "day": day, "diameter_mm": float(size)}
                )  # fmt: skip
    return pd.DataFrame(rows)


def vision_rows(calipers: pd.DataFrame, *, neighbours: int = 1) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``fruitlet_sizes`` and ``fruitlet_tracks`` rows mirroring ``calipers``: one capture per cluster
    and day, one in-cluster detection per caliper fruit (diameter ``SLOPE * d + INTERCEPT``) and
    ``neighbours`` out-of-cluster detections of 50 mm (which must never count)."""
    sizes, tracks = [], []
    for (tag_id, day), group in calipers.groupby(["tag_id", "day"], sort=True):
        capture = f"{day}__{tag_id:04d}"
        detections = [
            (f"v{tag_id}/{f}", SLOPE * d + INTERCEPT, True)
            for f, d in zip(group.fruit, group.diameter_mm, strict=True)
        ]
        detections += [(None, 50.0, False)] * neighbours
        for i, (track, size, in_cluster) in enumerate(detections):
            sizes.append(
                {"day": day, "capture": capture, "tag_id": int(tag_id), "detection_id": i, "in_cluster": in_cluster,
                 "score": 0.9, "u_px": 10.0, "v_px": 10.0, "major_px": 30.0, "minor_px": 28.0,
                 "disparity_px": 300.0, "diameter_mm": float(size)}
            )  # fmt: skip
            if track is not None:
                tracks.append(
                    {
                        "day": day,
                        "capture": capture,
                        "detection_id": i,
                        "tag_id": int(tag_id),
                        "track_id": track,
                    }
                )
    return pd.DataFrame(sizes), pd.DataFrame(tracks)


# Two clusters; tag 7's fruit "c" is not found on the last day; tag 9's "z" grows slowly.
READINGS = {
    (7, "a"): [5.0, 6.0, 7.5],
    (7, "b"): [5.5, 6.6, 8.0],
    (7, "c"): [4.8, 5.0, None],
    (9, "x"): [6.0, 7.2, 8.8],
    (9, "y"): [6.2, 7.0, 8.6],
    (9, "z"): [5.9, 6.0, 6.1],
}
