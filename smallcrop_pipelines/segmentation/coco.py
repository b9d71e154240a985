"""COCO instance-segmentation files: read, write, run-length (RLE) and polygon masks.

A dataset is a folder with ``annotations.json`` (the COCO "instances" format) and the images it
names. ``file_name`` is resolved against the JSON's folder, then against its ``images/``
sub-folder (the layout :func:`write_coco` and the simulator's exporter write).

Categories are matched by **name**, so any ids work:

* ``fruitlet_cluster`` — a fruitlet of the tagged (target) cluster -> class :data:`CLUSTER` (1);
* ``fruitlet_other`` — any other fruitlet -> class :data:`OTHER` (2).

Annotations of other categories (for example a tag) and crowd annotations (``iscrowd: 1``) are
kept out of :attr:`CocoDataset.annotations` and counted in :attr:`CocoDataset.ignored`; a file
with none of the two fruitlet categories is an error (a misspelt name would otherwise train on
nothing).

Masks: ``segmentation`` may be polygons (``[[x0, y0, x1, y1, ...], ...]``, pixel-edge
coordinates as in COCO: pixel ``(i, j)`` covers ``[i, i+1) x [j, j+1)``; a pixel belongs to the
polygon when its centre does), uncompressed RLE (``{"counts": [int, ...], "size": [h, w]}``) or
compressed RLE (``counts`` a string, the pycocotools encoding). RLE runs are over the
column-major (Fortran-order) pixels and start with a run of zeros (possibly 0). The writer
writes uncompressed RLE by default (exact, readable by pycocotools and detectron2).

Every problem with a file is an :class:`~smallcrop_pipelines.errors.InputError` naming the file
and the field (``annotations[3].segmentation.size``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from smallcrop_pipelines.errors import InputError

ANNOTATIONS_NAME = "annotations.json"
IMAGES_DIR = "images"
#: Class labels of the detector (0 is the background).
CLUSTER, OTHER = 1, 2
CATEGORY_NAMES = {CLUSTER: "fruitlet_cluster", OTHER: "fruitlet_other"}
LABEL_OF_NAME = {name: label for label, name in CATEGORY_NAMES.items()}
#: The categories :func:`write_coco` writes (ids equal the class labels).
CATEGORIES = tuple(
    {"id": label, "name": name, "supercategory": "fruitlet"} for label, name in CATEGORY_NAMES.items()
)


# --------------------------------------------------------------------------- RLE and polygons


def rle_encode(mask: np.ndarray, *, compressed: bool = False) -> dict[str, Any]:
    """COCO RLE of an (H, W) mask (truthy = inside).

    Returns:
        ``{"size": [h, w], "counts": [...]}`` (uncompressed) or ``counts`` as the pycocotools
        string when ``compressed``.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D (got shape {mask.shape})")
    h, w = mask.shape
    flat = mask.astype(bool).ravel(order="F")
    if flat.size == 0:
        counts: list[int] = []
    else:
        change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
        bounds = np.concatenate([[0], change, [flat.size]])
        counts = np.diff(bounds).astype(np.int64).tolist()
        if flat[0]:
            counts = [0, *counts]
    return {"size": [int(h), int(w)], "counts": _counts_to_string(counts) if compressed else counts}


def rle_decode(rle: dict[str, Any]) -> np.ndarray:
    """The (H, W) bool mask of a COCO RLE (uncompressed list or compressed string ``counts``).

    Raises:
        ValueError: malformed ``size`` or ``counts`` (negative runs, runs that do not add up to
            ``h * w``).
    """
    size = rle.get("size")
    if (
        not isinstance(size, list | tuple)
        or len(size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in size)
    ):
        raise ValueError(f"size must be [height, width] of non-negative integers (got {size!r})")
    h, w = int(size[0]), int(size[1])
    counts = rle.get("counts")
    if isinstance(counts, str | bytes):
        runs = _counts_from_string(counts.decode("ascii") if isinstance(counts, bytes) else counts)
    elif isinstance(counts, list | tuple) and all(
        isinstance(v, int) and not isinstance(v, bool) for v in counts
    ):
        runs = [int(v) for v in counts]
    else:
        raise ValueError("counts must be a list of integers or a compressed RLE string")
    if any(v < 0 for v in runs):
        raise ValueError("counts must not be negative")
    if sum(runs) != h * w:
        raise ValueError(f"runs add up to {sum(runs)} pixels, size {h}x{w} has {h * w}")
    values = np.zeros(len(runs), dtype=bool)
    values[1::2] = True
    flat = np.repeat(values, runs)
    return flat.reshape((w, h)).T.copy() if h * w else np.zeros((h, w), dtype=bool)


def _counts_to_string(counts: Sequence[int]) -> str:
    """pycocotools' ``rleToString``: LEB128-like 6-bit groups of the runs (delta-coded from the 3rd)."""
    out: list[str] = []
    for i, run in enumerate(counts):
        x = int(run) - (int(counts[i - 2]) if i > 2 else 0)
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def _counts_from_string(text: str) -> list[int]:
    """pycocotools' ``rleFrString`` (inverse of :func:`_counts_to_string`)."""
    counts: list[int] = []
    p = 0
    while p < len(text):
        x, k, more = 0, 0, True
        while more:
            if p >= len(text):
                raise ValueError("compressed counts end in the middle of a number")
            c = ord(text[p]) - 48
            if not 0 <= c < 64:
                raise ValueError(f"compressed counts contain an invalid character {text[p]!r}")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def polygons_to_mask(polygons: Sequence[Sequence[float]], height: int, width: int) -> np.ndarray:
    """(H, W) bool mask of COCO polygons: pixels whose centre ``(i + 0.5, j + 0.5)`` lies inside any.

    Raises:
        ValueError: a polygon with fewer than 3 points, an odd number of coordinates, or
            non-finite coordinates.
    """
    from matplotlib.path import Path as MplPath

    mask = np.zeros((height, width), dtype=bool)
    for k, poly in enumerate(polygons):
        xy = np.asarray(poly, dtype=np.float64).ravel()
        if xy.size < 6 or xy.size % 2:
            raise ValueError(f"polygon {k} needs an even number (>= 6) of coordinates (got {xy.size})")
        if not np.all(np.isfinite(xy)):
            raise ValueError(f"polygon {k} has non-finite coordinates")
        pts = xy.reshape(-1, 2)
        x0 = max(int(np.floor(pts[:, 0].min())), 0)
        x1 = min(int(np.ceil(pts[:, 0].max())), width)
        y0 = max(int(np.floor(pts[:, 1].min())), 0)
        y1 = min(int(np.ceil(pts[:, 1].max())), height)
        if x1 <= x0 or y1 <= y0:
            continue
        xs, ys = np.meshgrid(np.arange(x0, x1) + 0.5, np.arange(y0, y1) + 0.5)
        inside = MplPath(pts).contains_points(np.column_stack([xs.ravel(), ys.ravel()]))
        mask[y0:y1, x0:x1] |= inside.reshape(y1 - y0, x1 - x0)
    return mask


def mask_bbox(mask: np.ndarray) -> list[float]:
    """COCO ``bbox`` ``[x, y, w, h]`` of a mask's pixels (zeros for an empty mask)."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return [0.0, 0.0, 0.0, 0.0]
    return [float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1)]


# --------------------------------------------------------------------------- the dataset


@dataclass(frozen=True)
class CocoImage:
    """One ``images[]`` entry: ``file_name`` is relative to the dataset folder (or its images/)."""

    id: int
    file_name: str
    width: int
    height: int
    extra: dict[str, Any] = field(default_factory=dict, compare=False)


@dataclass(frozen=True, eq=False)
class CocoAnnotation:
    """One fruitlet annotation.

    Attributes:
        id, image_id: as in the file.
        label: :data:`CLUSTER` or :data:`OTHER` (from the category's name).
        segmentation: the file's ``segmentation`` (polygons or RLE), checked but not decoded.
        where: the annotation's place in the file (``annotations[3]``), for error messages.
    """

    id: int
    image_id: int
    label: int
    segmentation: Any
    where: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def mask(self, height: int, width: int) -> np.ndarray:
        """(H, W) bool mask (RLE decoded or polygons rasterised)."""
        if isinstance(self.segmentation, dict):
            return rle_decode(self.segmentation)
        return polygons_to_mask(self.segmentation, height, width)


@dataclass(frozen=True, eq=False)
class CocoDataset:
    """A read COCO file: images, fruitlet annotations, and what was left out.

    Attributes:
        path: the ``annotations.json`` file.
        images: every image entry, in file order.
        annotations: the fruitlet annotations (non-crowd, one of the two categories), file order.
        ignored: annotations left out (other categories, crowd), counted by reason.
    """

    path: Path
    images: tuple[CocoImage, ...]
    annotations: tuple[CocoAnnotation, ...]
    ignored: dict[str, int] = field(default_factory=dict)

    @property
    def folder(self) -> Path:
        return self.path.parent

    def image_path(self, image: CocoImage) -> Path:
        """The image file: ``<folder>/<file_name>`` if it exists, else ``<folder>/images/<file_name>``."""
        direct = self.folder / image.file_name
        if direct.is_file():
            return direct
        return self.folder / IMAGES_DIR / image.file_name

    def annotations_of(self, image_id: int) -> list[CocoAnnotation]:
        return [a for a in self.annotations if a.image_id == image_id]

    def instances(self, image: CocoImage) -> tuple[np.ndarray, np.ndarray]:
        """``(masks (N, H, W) bool, labels (N,) int64)`` of one image's annotations (file order).

        Raises:
            InputError: a segmentation that does not decode, or an RLE of another size than the
                image (field ``annotations[k].segmentation``).
        """
        anns = self.annotations_of(image.id)
        masks = np.zeros((len(anns), image.height, image.width), dtype=bool)
        for k, ann in enumerate(anns):
            try:
                m = ann.mask(image.height, image.width)
            except ValueError as err:
                raise InputError(self.path, f"{ann.where}.segmentation", str(err)) from None
            if m.shape != (image.height, image.width):
                raise InputError(
                    self.path,
                    f"{ann.where}.segmentation.size",
                    f"RLE size {list(m.shape)} differs from image {image.id}'s "
                    f"[{image.height}, {image.width}]",
                )
            masks[k] = m
        return masks, np.array([a.label for a in anns], dtype=np.int64)

    def read_image(self, image: CocoImage) -> np.ndarray:
        """(H, W, 3) uint8 RGB of an image entry.

        Raises:
            InputError: missing or unreadable file, or of another size than the entry says.
        """
        from smallcrop_pipelines.capture.frames import read_image

        path = self.image_path(image)
        if not path.is_file():
            raise InputError(
                self.path, f"images[id={image.id}].file_name", f"image file {image.file_name!r} not found"
            )
        rgb = read_image(path)
        if rgb.shape[:2] != (image.height, image.width):
            raise InputError(
                path,
                None,
                f"image is {rgb.shape[1]}x{rgb.shape[0]}, {self.path.name} says {image.width}x{image.height}",
            )
        return rgb

    @property
    def n_instances(self) -> int:
        return len(self.annotations)

    def n_by_label(self) -> dict[str, int]:
        """Annotations per category name."""
        out = {name: 0 for name in CATEGORY_NAMES.values()}
        for a in self.annotations:
            out[CATEGORY_NAMES[a.label]] += 1
        return out


def _int(value: Any, path: Path, where: str, *, minimum: int | None = None) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise InputError(path, where, f"must be an integer (got {value!r})")
    if minimum is not None and value < minimum:
        raise InputError(path, where, f"must be >= {minimum} (got {value})")
    return value


def _list(doc: dict[str, Any], key: str, path: Path) -> list[Any]:
    if key not in doc:
        raise InputError(path, key, "missing (a COCO instances file needs images, annotations, categories)")
    value = doc[key]
    if not isinstance(value, list):
        raise InputError(path, key, f"must be a list (got {type(value).__name__})")
    return value


def _check_segmentation(seg: Any, path: Path, where: str, image: CocoImage) -> None:
    if isinstance(seg, dict):
        try:
            mask = rle_decode(seg)
        except ValueError as err:
            raise InputError(path, where, str(err)) from None
        if mask.shape != (image.height, image.width):
            raise InputError(
                path,
                f"{where}.size",
                f"RLE size {list(mask.shape)} differs from image {image.id}'s [{image.height}, {image.width}]",
            )
        return
    if not isinstance(seg, list) or not seg:
        raise InputError(path, where, "must be a non-empty list of polygons or an RLE mapping")
    for k, poly in enumerate(seg):
        if not isinstance(poly, list) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in poly
        ):
            raise InputError(
                path, f"{where}[{k}]", "a polygon must be a flat list of numbers x0, y0, x1, y1, ..."
            )
        if len(poly) < 6 or len(poly) % 2:
            raise InputError(
                path,
                f"{where}[{k}]",
                f"a polygon needs an even number (>= 6) of coordinates (got {len(poly)})",
            )
        if not np.all(np.isfinite(np.asarray(poly, dtype=np.float64))):
            raise InputError(path, f"{where}[{k}]", "coordinates must be finite")


def read_coco(path: str | os.PathLike[str]) -> CocoDataset:
    """Read and check a COCO instances file (or a folder holding ``annotations.json``).

    Checks: JSON object with ``images``, ``annotations`` and ``categories`` lists; unique image,
    annotation and category ids; positive image sizes; every annotation's ``image_id`` and
    ``category_id`` known; segmentations well formed (RLE runs adding up to the image's size).
    Image files are not opened here (see :meth:`CocoDataset.read_image`).

    Raises:
        InputError: naming the file and the field.
    """
    path = Path(path)
    if path.is_dir():
        path = path / ANNOTATIONS_NAME
    if not path.is_file():
        raise InputError(path, None, "COCO annotations file not found")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(path, None, f"not valid JSON ({err})") from None
    if not isinstance(doc, dict):
        raise InputError(path, None, f"must be a JSON object (got {type(doc).__name__})")

    labels: dict[int, int | None] = {}
    for k, cat in enumerate(_list(doc, "categories", path)):
        where = f"categories[{k}]"
        if not isinstance(cat, dict):
            raise InputError(path, where, "must be an object with id and name")
        cid = _int(cat.get("id"), path, f"{where}.id")
        if cid in labels:
            raise InputError(path, f"{where}.id", f"duplicate category id {cid}")
        name = cat.get("name")
        if not isinstance(name, str):
            raise InputError(path, f"{where}.name", f"must be a string (got {name!r})")
        labels[cid] = LABEL_OF_NAME.get(name)
    if not any(v is not None for v in labels.values()):
        raise InputError(
            path,
            "categories",
            f"none of the fruitlet categories {sorted(LABEL_OF_NAME)} (names are matched exactly)",
        )

    images: dict[int, CocoImage] = {}
    for k, entry in enumerate(_list(doc, "images", path)):
        where = f"images[{k}]"
        if not isinstance(entry, dict):
            raise InputError(path, where, "must be an object with id, file_name, width, height")
        iid = _int(entry.get("id"), path, f"{where}.id")
        if iid in images:
            raise InputError(path, f"{where}.id", f"duplicate image id {iid}")
        name = entry.get("file_name")
        if not isinstance(name, str) or not name:
            raise InputError(path, f"{where}.file_name", f"must be a non-empty string (got {name!r})")
        width = _int(entry.get("width"), path, f"{where}.width", minimum=1)
        height = _int(entry.get("height"), path, f"{where}.height", minimum=1)
        extra = {key: v for key, v in entry.items() if key not in ("id", "file_name", "width", "height")}
        images[iid] = CocoImage(iid, name, width, height, extra)

    annotations: list[CocoAnnotation] = []
    ignored: dict[str, int] = {}
    seen: set[int] = set()
    for k, ann in enumerate(_list(doc, "annotations", path)):
        where = f"annotations[{k}]"
        if not isinstance(ann, dict):
            raise InputError(path, where, "must be an object")
        aid = _int(ann.get("id"), path, f"{where}.id")
        if aid in seen:
            raise InputError(path, f"{where}.id", f"duplicate annotation id {aid}")
        seen.add(aid)
        iid = _int(ann.get("image_id"), path, f"{where}.image_id")
        if iid not in images:
            raise InputError(path, f"{where}.image_id", f"no image with id {iid}")
        cid = _int(ann.get("category_id"), path, f"{where}.category_id")
        if cid not in labels:
            raise InputError(path, f"{where}.category_id", f"no category with id {cid}")
        if "segmentation" not in ann:
            raise InputError(path, f"{where}.segmentation", "missing (instance masks are needed)")
        crowd = ann.get("iscrowd", 0)
        if crowd not in (0, 1, False, True):
            raise InputError(path, f"{where}.iscrowd", f"must be 0 or 1 (got {crowd!r})")
        _check_segmentation(ann["segmentation"], path, f"{where}.segmentation", images[iid])
        if labels[cid] is None:
            ignored["other_category"] = ignored.get("other_category", 0) + 1
            continue
        if crowd:
            ignored["iscrowd"] = ignored.get("iscrowd", 0) + 1
            continue
        extra = {
            key: v
            for key, v in ann.items()
            if key not in ("id", "image_id", "category_id", "segmentation", "iscrowd")
        }
        annotations.append(CocoAnnotation(aid, iid, int(labels[cid]), ann["segmentation"], where, extra))
    return CocoDataset(path, tuple(images.values()), tuple(annotations), ignored)


def annotation_entry(
    ann_id: int,
    image_id: int,
    label: int,
    mask: np.ndarray,
    *,
    compressed: bool = False,
    **extra: Any,
) -> dict[str, Any]:
    """A COCO ``annotations[]`` entry of a fruitlet mask (RLE segmentation, bbox, area)."""
    if label not in CATEGORY_NAMES:
        raise ValueError(
            f"label must be {CLUSTER} (fruitlet_cluster) or {OTHER} (fruitlet_other), got {label}"
        )
    mask = np.asarray(mask, dtype=bool)
    return {
        "id": int(ann_id),
        "image_id": int(image_id),
        "category_id": int(label),
        "segmentation": rle_encode(mask, compressed=compressed),
        "area": int(mask.sum()),
        "bbox": mask_bbox(mask),
        "iscrowd": 0,
        **extra,
    }


def write_coco(
    path: str | os.PathLike[str],
    images: Iterable[CocoImage],
    annotations: Iterable[dict[str, Any]],
    *,
    info: dict[str, Any] | None = None,
) -> Path:
    """Write a COCO instances file (categories :data:`CATEGORIES`), atomically.

    Args:
        path: the JSON file, or a folder (then ``<folder>/annotations.json``).
        images: the image entries (their files are the caller's to write).
        annotations: entries from :func:`annotation_entry`.
        info: optional COCO ``info`` mapping.
    """
    path = Path(path)
    if path.suffix.lower() != ".json":
        path = path / ANNOTATIONS_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "info": dict(info or {}),
        "images": [
            {**im.extra, "id": im.id, "file_name": im.file_name, "width": im.width, "height": im.height}
            for im in images
        ],
        "annotations": list(annotations),
        "categories": [dict(c) for c in CATEGORIES],
    }
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, separators=(",", ":")), encoding="utf-8")
    tmp.replace(path)
    return path
