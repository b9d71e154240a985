"""Export a simulated fruitlet season as a COCO instance-segmentation dataset (training labels).

:func:`export_fruitlet_coco` renders the captures of
:func:`~smallcrop_pipelines.sim.season.iter_fruitlet_season` (same arguments and seed -> the same
images as ``smallcrop simulate fruitlets``) and writes ``OUT/images/<day>_<capture>.png`` (the
rectified left image) and ``OUT/annotations.json``: one annotation per fruitlet with at least
``min_area_px`` visible pixels in the left instance mask (its visible pixels, uncompressed RLE),
category ``fruitlet_cluster`` for the target cluster (cluster 0, the one the tag hangs beside)
and ``fruitlet_other`` for the neighbouring cluster. Image entries carry ``day``, ``capture``
and ``tag_id``; annotations carry ``fruit_id`` (stable across days) — extra COCO fields other
tools ignore.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from smallcrop_pipelines.capture.frames import write_image
from smallcrop_pipelines.segmentation.coco import (
    CLUSTER,
    IMAGES_DIR,
    OTHER,
    CocoImage,
    annotation_entry,
    write_coco,
)
from smallcrop_pipelines.sim.season import iter_fruitlet_season

#: The cluster index of the tagged cluster in simulated scenes (sim.generate: target = 0).
TARGET_CLUSTER = 0


@dataclass(frozen=True)
class CocoExport:
    """What :func:`export_fruitlet_coco` wrote."""

    annotations_path: Path
    n_images: int
    n_cluster: int  # annotations of category fruitlet_cluster
    n_other: int  # annotations of category fruitlet_other

    @property
    def n_annotations(self) -> int:
        return self.n_cluster + self.n_other


def export_fruitlet_coco(
    out: str | Path,
    *,
    n_clusters: int = 4,
    days: Sequence[str | dt.date],
    seed: int = 0,
    width: int = 1440,
    height: int = 1080,
    min_area_px: int = 1,
) -> CocoExport:
    """Write a simulated season's left images and fruitlet masks as a COCO dataset under ``out``.

    Args:
        out: the dataset folder (created): ``annotations.json`` and ``images/``.
        n_clusters, days, seed, width, height: as for
            :func:`~smallcrop_pipelines.sim.season.simulate_fruitlet_season`.
        min_area_px: fruitlets with fewer visible pixels are not annotated (1: every visible one).
    """
    out = Path(out)
    images: list[CocoImage] = []
    annotations: list[dict] = []
    counts = {CLUSTER: 0, OTHER: 0}
    captures = iter_fruitlet_season(n_clusters=n_clusters, days=days, seed=seed, width=width, height=height)
    for image_id, cap in enumerate(captures, start=1):
        view = cap.view
        name = f"{cap.day}_{cap.capture}.png"
        write_image(out / IMAGES_DIR / name, view.left)
        h, w = view.instance_mask.shape
        images.append(
            CocoImage(
                image_id,
                name,
                w,
                h,
                {"day": cap.day, "capture": cap.capture, "tag_id": cap.scene.tags[0].tag_id},
            )
        )
        objects = {o.id: o for o in cap.scene.objects}
        fruit_of_object = {oid: fid for fid, oid in cap.fruit_object_ids.items()}
        for label in sorted(view.label_to_id):
            obj = objects[view.label_to_id[label]]
            if obj.kind != "fruitlet":
                continue
            mask = view.instance_mask == label
            if int(mask.sum()) < max(1, min_area_px):
                continue
            category = CLUSTER if obj.cluster == TARGET_CLUSTER else OTHER
            counts[category] += 1
            annotations.append(
                annotation_entry(
                    len(annotations) + 1,
                    image_id,
                    category,
                    mask,
                    fruit_id=int(fruit_of_object[obj.id]),
                )
            )
    info = {
        "description": "smallcrop simulated fruitlet season (left images, visible fruitlet masks)",
        "seed": int(seed),
        "clusters": int(n_clusters),
        "days": [str(d) for d in days],
    }
    path = write_coco(out, images, annotations, info=info)
    return CocoExport(path, len(images), counts[CLUSTER], counts[OTHER])
