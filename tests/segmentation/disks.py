"""Tiny synthetic instance-segmentation data: bright disks on a dark, slightly noisy background.

Red disks are class 1 (``fruitlet_cluster``), green disks class 2 (``fruitlet_other``); disks
never overlap. :func:`trained_disk_model` trains the default small Mask R-CNN on them once per
test session (about 8 s on 2 cores) for the tests that need a network that detects something.
"""

from functools import lru_cache

import numpy as np

from smallcrop_pipelines.segmentation.coco import CLUSTER, OTHER
from smallcrop_pipelines.segmentation.maskrcnn import MaskRCNNArch, Sample, TrainSettings, train

H, W = 96, 128
COLOURS = {CLUSTER: (220, 60, 60), OTHER: (60, 220, 60)}
ARCH = MaskRCNNArch(min_size=H, max_size=W)  # no resize: anchors of 16/32/64 px fit the disks


def disk_samples(n: int, seed: int, h: int = H, w: int = W) -> list[Sample]:
    """``n`` images with 2–4 non-overlapping disks of radius 6–12 px each."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w]
    out = []
    for _ in range(n):
        image = (20 + rng.integers(0, 10, (h, w, 3))).astype(np.uint8)
        masks, labels = [], []
        for k in range(int(rng.integers(2, 5))):
            r = rng.uniform(6, 12)
            cx, cy = rng.uniform(r + 1, w - r - 1), rng.uniform(r + 1, h - r - 1)
            m = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
            if any((m & o).any() for o in masks):
                continue
            label = CLUSTER if k % 2 == 0 else OTHER
            image[m] = COLOURS[label]
            masks.append(m)
            labels.append(label)
        out.append(Sample(image, np.array(masks), np.array(labels, dtype=np.int64)))
    return out


@lru_cache(maxsize=1)
def trained_disk_model():
    """(TrainResult) the small Mask R-CNN after 40 steps on 8 disk images (cached per session)."""
    return train(
        disk_samples(8, seed=0),
        arch=ARCH,
        settings=TrainSettings(steps=40, batch_size=2, seed=0),
        device="cpu",
    )
