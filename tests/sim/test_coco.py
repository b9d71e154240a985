"""COCO export of a simulated fruitlet season: masks equal the instance masks, categories follow clusters."""

import json

import numpy as np

from smallcrop_pipelines.capture.frames import read_image
from smallcrop_pipelines.cli import main
from smallcrop_pipelines.segmentation.coco import CLUSTER, OTHER, read_coco
from smallcrop_pipelines.sim.coco import export_fruitlet_coco
from smallcrop_pipelines.sim.season import iter_fruitlet_season

ARGS = {"n_clusters": 2, "days": ["2024-05-01", "2024-05-04"], "seed": 3, "width": 160, "height": 120}


def test_every_visible_fruitlet_is_annotated_with_its_instance_mask_and_cluster(tmp_path):
    done = export_fruitlet_coco(tmp_path / "coco", **ARGS)
    ds = read_coco(done.annotations_path)
    assert done.n_images == len(ds.images) == 4
    assert done.n_annotations == ds.n_instances and done.n_cluster > 0 and done.n_other > 0
    by_capture = {(im.extra["day"], im.extra["capture"]): im for im in ds.images}
    checked = 0
    for cap in iter_fruitlet_season(**ARGS):
        image = by_capture[(cap.day, cap.capture)]
        np.testing.assert_array_equal(read_image(ds.image_path(image)), cap.view.left)
        assert image.extra["tag_id"] == cap.scene.tags[0].tag_id
        anns = {a.extra["fruit_id"]: a for a in ds.annotations_of(image.id)}
        label_of = {oid: lab for lab, oid in cap.view.label_to_id.items()}
        objects = {o.id: o for o in cap.scene.objects}
        for fruit_id, oid in cap.fruit_object_ids.items():
            truth = cap.view.instance_mask == label_of[oid]
            if not truth.any():  # hidden fruit: no annotation
                assert fruit_id not in anns
                continue
            ann = anns.pop(fruit_id)
            np.testing.assert_array_equal(ann.mask(image.height, image.width), truth)
            assert ann.label == (CLUSTER if objects[oid].cluster == 0 else OTHER)
            checked += 1
        assert not anns  # nothing but fruitlets
    assert checked == ds.n_instances
    doc = json.loads(done.annotations_path.read_text())
    assert {c["name"] for c in doc["categories"]} == {"fruitlet_cluster", "fruitlet_other"}
    assert all(a["area"] == sum(a["segmentation"]["counts"][1::2]) for a in doc["annotations"])


def test_same_seed_writes_the_same_dataset(tmp_path):
    a = export_fruitlet_coco(tmp_path / "a", **{**ARGS, "days": ["2024-05-01"]})
    b = export_fruitlet_coco(tmp_path / "b", **{**ARGS, "days": ["2024-05-01"]})
    assert a.annotations_path.read_bytes() == b.annotations_path.read_bytes()


def test_cli_simulate_coco(tmp_path, capsys):
    out = tmp_path / "coco"
    argv = ["simulate", "coco", "--out", str(out), "--clusters", "1", "--days", "2024-05-01"]
    assert main([*argv, "--width", "160", "--height", "120", "--seed", "2"]) == 0
    printed = capsys.readouterr().out
    ds = read_coco(out)
    assert len(ds.images) == 1 and f"{ds.n_instances} fruitlet mask(s)" in printed
    assert (out / "images" / ds.images[0].file_name).is_file()
    assert main(["simulate", "coco", "--out", str(out), "--days", "May 1"]) == 2
    assert "--days must be YYYY-MM-DD" in capsys.readouterr().err
