"""COCO instance files: RLE on analytic masks, polygons, round trips and malformed files."""

import json

import numpy as np
import pytest

from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.segmentation.coco import (
    CLUSTER,
    OTHER,
    CocoImage,
    annotation_entry,
    mask_bbox,
    polygons_to_mask,
    read_coco,
    rle_decode,
    rle_encode,
    write_coco,
)


def test_rle_of_an_analytic_mask_counts_column_major_runs_from_zero():
    # 3 rows x 4 columns; column-major pixels: col0 = 0,0,0  col1 = 0,1,1  col2 = 0,1,1  col3 = 0,0,0
    mask = np.zeros((3, 4), dtype=bool)
    mask[1:3, 1:3] = True
    rle = rle_encode(mask)
    assert rle == {"size": [3, 4], "counts": [4, 2, 1, 2, 3]}
    # a mask whose first pixel is set starts with an empty run of zeros
    full = np.ones((2, 2), dtype=bool)
    assert rle_encode(full)["counts"] == [0, 4]
    assert rle_encode(np.zeros((2, 3), bool))["counts"] == [6]
    np.testing.assert_array_equal(rle_decode(rle), mask)


def test_rle_round_trip_on_a_disk_and_random_masks_uncompressed_and_compressed():
    yy, xx = np.mgrid[:57, :83]
    disk = (xx - 40.2) ** 2 + (yy - 20.7) ** 2 <= 15.5**2
    rng = np.random.default_rng(1)
    masks = [disk, rng.random((31, 17)) < 0.5, np.ones((5, 7), bool), np.zeros((4, 4), bool)]
    for m in masks:
        for compressed in (False, True):
            rle = rle_encode(m, compressed=compressed)
            assert isinstance(rle["counts"], str if compressed else list)
            np.testing.assert_array_equal(rle_decode(rle), m)
    # runs of a disk add up to its area
    counts = rle_encode(disk)["counts"]
    assert sum(counts[1::2]) == disk.sum() and sum(counts) == disk.size


def test_compressed_counts_follow_the_pycocotools_encoding():
    # runs 3, 2, 40: '3' '2' and 40 = 8 + 1*32 -> chr(48 + 8 + 32) 'X' then chr(48 + 1) '1'
    rle = {"size": [5, 9], "counts": "32X1"}
    assert rle_encode(rle_decode(rle), compressed=True)["counts"] == "32X1"
    assert rle_encode(rle_decode(rle))["counts"] == [3, 2, 40]
    # from the 4th run on, differences to the run two before are coded (may be negative)
    runs = [1, 5, 2, 3, 30, 4]
    m = rle_decode({"size": [5, 9], "counts": runs})
    text = rle_encode(m, compressed=True)["counts"]
    assert rle_decode({"size": [5, 9], "counts": text}).tolist() == m.tolist()


def test_polygon_covers_the_pixels_whose_centres_are_inside():
    # an axis-aligned square with pixel-edge corners (2, 1) - (6, 4) covers columns 2..5, rows 1..3
    m = polygons_to_mask([[2, 1, 6, 1, 6, 4, 2, 4]], 6, 8)
    expected = np.zeros((6, 8), bool)
    expected[1:4, 2:6] = True
    np.testing.assert_array_equal(m, expected)
    # a triangle: pixel (x=0, y=3) centre (0.5, 3.5) is inside x <= y, pixel (3, 0) is not
    tri = polygons_to_mask([[0, 0, 0, 8, 8, 8]], 8, 8)
    assert tri[3, 0] and not tri[0, 3]
    assert mask_bbox(expected) == [2.0, 1.0, 4.0, 3.0]


def _dataset(tmp_path, compressed=False):
    h, w = 20, 30
    yy, xx = np.mgrid[:h, :w]
    a = (xx - 8) ** 2 + (yy - 9) ** 2 <= 16
    b = (xx - 20) ** 2 + (yy - 10) ** 2 <= 25
    images = [CocoImage(1, "one.png", w, h, {"day": "2024-05-01"}), CocoImage(7, "two.png", w, h)]
    anns = [
        annotation_entry(1, 1, CLUSTER, a, compressed=compressed, fruit_id=3),
        annotation_entry(2, 1, OTHER, b, compressed=compressed),
        annotation_entry(5, 7, OTHER, a, compressed=compressed),
    ]
    return write_coco(tmp_path / "set", images, anns), (a, b)


@pytest.mark.parametrize("compressed", [False, True])
def test_write_read_round_trip(tmp_path, compressed):
    path, (a, b) = _dataset(tmp_path, compressed)
    assert path.name == "annotations.json"
    ds = read_coco(path.parent)  # the folder works as well as the file
    assert [im.id for im in ds.images] == [1, 7] and ds.images[0].extra == {"day": "2024-05-01"}
    assert ds.n_instances == 3 and ds.n_by_label() == {"fruitlet_cluster": 1, "fruitlet_other": 2}
    masks, labels = ds.instances(ds.images[0])
    assert labels.tolist() == [CLUSTER, OTHER]
    np.testing.assert_array_equal(masks[0], a)
    np.testing.assert_array_equal(masks[1], b)
    assert ds.annotations[0].extra["fruit_id"] == 3
    doc = json.loads(path.read_text())
    assert doc["annotations"][0]["area"] == int(a.sum())
    assert doc["annotations"][0]["bbox"] == mask_bbox(a)
    assert {c["name"]: c["id"] for c in doc["categories"]} == {"fruitlet_cluster": 1, "fruitlet_other": 2}


def _doc(tmp_path):
    path, _ = _dataset(tmp_path)
    return path, json.loads(path.read_text())


def _write(path, doc):
    path.write_text(json.dumps(doc))
    return path


def test_categories_are_matched_by_name_and_others_ignored(tmp_path):
    path, doc = _doc(tmp_path)
    doc["categories"] = [
        {"id": 10, "name": "fruitlet_other"},
        {"id": 20, "name": "fruitlet_cluster"},
        {"id": 30, "name": "tag"},
    ]
    doc["annotations"][0]["category_id"] = 20
    doc["annotations"][1]["category_id"] = 30  # a tag: ignored
    doc["annotations"][2]["category_id"] = 10
    doc["annotations"][2]["iscrowd"] = 1  # crowd: ignored
    ds = read_coco(_write(path, doc))
    assert [a.label for a in ds.annotations] == [CLUSTER]
    assert ds.ignored == {"other_category": 1, "iscrowd": 1}


def test_polygon_annotations_are_read(tmp_path):
    path, doc = _doc(tmp_path)
    doc["annotations"][0]["segmentation"] = [[2, 1, 6, 1, 6, 4, 2, 4]]
    ds = read_coco(_write(path, doc))
    masks, _ = ds.instances(ds.images[0])
    assert masks[0].sum() == 12 and masks[0][1:4, 2:6].all()


@pytest.mark.parametrize(
    ("change", "field", "words"),
    [
        (lambda d: d.pop("images"), "images", "missing"),
        (lambda d: d.__setitem__("annotations", {}), "annotations", "list"),
        (lambda d: d["images"][1].__setitem__("width", 0), "images[1].width", ">= 1"),
        (lambda d: d["images"][0].pop("file_name"), "images[0].file_name", "string"),
        (lambda d: d["images"][1].__setitem__("id", 1), "images[1].id", "duplicate"),
        (lambda d: d["annotations"][2].__setitem__("image_id", 99), "annotations[2].image_id", "no image"),
        (
            lambda d: d["annotations"][1].__setitem__("category_id", 9),
            "annotations[1].category_id",
            "no category",
        ),
        (lambda d: d["annotations"][1].__setitem__("id", 1), "annotations[1].id", "duplicate"),
        (lambda d: d["annotations"][0].pop("segmentation"), "annotations[0].segmentation", "missing"),
        (
            lambda d: d["annotations"][0]["segmentation"].__setitem__("size", [20, 31]),
            "annotations[0].segmentation",
            "add up",
        ),
        (
            lambda d: d["annotations"][0].__setitem__("segmentation", {"size": [30, 20], "counts": [600]}),
            "annotations[0].segmentation.size",
            "differs",
        ),
        (
            lambda d: d["annotations"][0]["segmentation"].__setitem__("counts", [700, -100]),
            "annotations[0].segmentation",
            "negative",
        ),
        (
            lambda d: d["annotations"][0].__setitem__("segmentation", [[1, 2, 3, 4]]),
            "annotations[0].segmentation[0]",
            ">= 6",
        ),
        (
            lambda d: d["annotations"][0].__setitem__("segmentation", "x"),
            "annotations[0].segmentation",
            "polygons",
        ),
        (
            lambda d: d.__setitem__("categories", [{"id": 1, "name": "apple"}]),
            "categories",
            "none of the fruitlet",
        ),
        (lambda d: d["categories"][1].__setitem__("id", 1), "categories[1].id", "duplicate"),
    ],
)
def test_malformed_files_name_the_file_and_field(tmp_path, change, field, words):
    path, doc = _doc(tmp_path)
    change(doc)
    with pytest.raises(InputError) as err:
        read_coco(_write(path, doc))
    assert err.value.path == str(path) and err.value.field == field
    assert words in err.value.reason


def test_unreadable_files(tmp_path):
    missing = tmp_path / "nope" / "annotations.json"
    with pytest.raises(InputError, match="not found") as err:
        read_coco(missing)
    assert err.value.path == str(missing)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON") as err:
        read_coco(bad)
    assert err.value.path == str(bad) and err.value.field is None
    bad.write_text("[1, 2]")
    with pytest.raises(InputError, match="JSON object"):
        read_coco(bad)


def test_images_are_resolved_in_the_folder_or_images_and_checked(tmp_path):
    from smallcrop_pipelines.capture.frames import write_image

    path, _ = _dataset(tmp_path)
    ds = read_coco(path)
    with pytest.raises(InputError, match="not found") as err:
        ds.read_image(ds.images[0])
    assert err.value.field == "images[id=1].file_name"
    rgb = np.random.default_rng(0).integers(0, 255, (20, 30, 3), dtype=np.uint8)
    write_image(path.parent / "images" / "one.png", rgb)
    np.testing.assert_array_equal(ds.read_image(ds.images[0]), rgb)
    write_image(path.parent / "two.png", rgb[:, :10])  # beside the JSON, of the wrong size
    with pytest.raises(InputError, match="10x20") as err:
        ds.read_image(ds.images[1])
    assert err.value.path == str(path.parent / "two.png")
