"""The ``segmentation_model`` asset: a Mask R-CNN for fruitlets trained from COCO labels.

Run it with a run config naming a COCO instance-segmentation dataset (``annotations.json`` and
its images; ``smallcrop simulate coco`` exports one from the simulator, any labelling tool that
writes COCO with the categories ``fruitlet_cluster`` / ``fruitlet_other`` works too)::

    ops:
      segmentation_model:
        config: {coco_dir: /data/fruitlets-coco, steps: 600}

It writes a checksummed weight file (default ``OUT/models/segmentation_model.pt``) that the
``maskrcnn`` segmentation backend loads (resource preset
``segmentation: {kind: maskrcnn, config: {weights_path: ...}}``). Trains on CUDA when available.
"""

import json
import time
from dataclasses import asdict
from pathlib import Path

import dagster as dg
import numpy as np
import pandas as pd
from upath import UPath

from smallcrop_pipelines.assets.metadata import markdown_table
from smallcrop_pipelines.resources.stores import ArrayStoreResource

GROUP = "segmentation"
#: Where the weights go under the output root unless the run config says otherwise.
DEFAULT_WEIGHTS = Path("models") / "segmentation_model.pt"
#: Most points of the loss curve kept in the metadata (longer runs are averaged into bins).
CURVE_POINTS = 200


class SegmentationTrainingConfig(dg.Config):
    """What to train on and for how long.

    ``steps`` optimiser steps of ``batch_size`` images each; ``epochs > 0`` overrides it with
    ``epochs * ceil(images / batch_size)``. ``min_size`` / ``max_size`` set the network's
    resize (the short side is scaled to ``min_size`` unless the long side would exceed
    ``max_size``); the default anchors (16, 32, 64 px of the resized image) suit fruitlets of
    about 15–60 px there (``anchor_sizes``: one per pyramid level, px of the resized image).
    ``crop_px > 0`` trains on random crops of that size (px of the resized image, mostly around
    a fruitlet) instead of whole images: several times faster on large images.
    ``val_coco_dir``, when given, is a held-out COCO set on which
    precision and recall (mask IoU >= 0.5) are measured after training.
    """

    coco_dir: str
    steps: int = 300
    epochs: int = 0
    batch_size: int = 2
    learning_rate: float = 1e-3
    min_size: int = 480
    max_size: int = 640
    anchor_sizes: list[int] = [16, 32, 64]
    crop_px: int = 0
    seed: int = 0
    device: str = "auto"
    output_path: str = ""
    val_coco_dir: str = ""
    val_score_threshold: float = 0.5


def _out_root(arrays: ArrayStoreResource) -> UPath:
    return UPath(arrays.url).parent


def _weights_path(config: SegmentationTrainingConfig, arrays: ArrayStoreResource) -> Path:
    if config.output_path:
        return Path(config.output_path).absolute()
    root = _out_root(arrays)
    if root.protocol not in ("", "file", "local"):
        raise ValueError(
            f"the output root {root} is not a local folder: set output_path to a local weights file"
        )
    return Path(root.path) / DEFAULT_WEIGHTS


def loss_curve(losses: list[float], points: int = CURVE_POINTS) -> dict[str, list[float]]:
    """``{"step": [...], "loss": [...]}``: every step, or the means of ``points`` equal bins."""
    n = len(losses)
    if n <= points:
        return {"step": list(range(1, n + 1)), "loss": [round(float(v), 5) for v in losses]}
    edges = np.linspace(0, n, points + 1).round().astype(int)
    return {
        "step": [int(b) for b in edges[1:]],
        "loss": [round(float(np.mean(losses[a:b])), 5) for a, b in zip(edges[:-1], edges[1:], strict=True)],
    }


@dg.asset(group_name=GROUP, code_version="1", kinds={"pytorch"})
def segmentation_model(
    context: dg.AssetExecutionContext, config: SegmentationTrainingConfig, arrays: ArrayStoreResource
) -> dg.MaterializeResult:
    """A Mask R-CNN fruitlet detector + segmenter trained from a COCO dataset (weights file).

    Metadata: the loss curve (JSON ``step`` / ``loss``, and a table of the five Mask R-CNN
    losses at ten points), the final loss (mean of the last 10 % of steps), images and
    instances per class, training time and device, the weights path and its sha256, and
    (with ``val_coco_dir``) held-out precision / recall.
    """
    from smallcrop_pipelines.segmentation.coco import read_coco
    from smallcrop_pipelines.segmentation.maskrcnn import (
        CocoSamples,
        MaskRCNNArch,
        TrainSettings,
        resolve_device,
        save_weights,
        train,
    )

    dataset = read_coco(config.coco_dir)
    if not dataset.images:
        raise ValueError(f"{dataset.path}: no images to train on")
    samples = CocoSamples(dataset)
    steps = config.steps
    if config.epochs > 0:
        steps = config.epochs * int(np.ceil(len(samples) / config.batch_size))
    arch = MaskRCNNArch(
        min_size=config.min_size, max_size=config.max_size, anchor_sizes=tuple(config.anchor_sizes)
    )
    settings = TrainSettings(
        steps=steps,
        batch_size=config.batch_size,
        learning_rate=config.learning_rate,
        seed=config.seed,
        crop_px=config.crop_px,
        log_every=max(1, steps // 20),
    )
    device = resolve_device(config.device)
    counts = dataset.n_by_label()
    context.log.info(
        f"{dataset.path}: {len(samples)} images, {dataset.n_instances} fruitlets ({counts}); "
        f"ignored {dataset.ignored or 'none'}; training {steps} steps of {config.batch_size} on {device}"
    )
    result = train(samples, arch=arch, settings=settings, device=device, log=context.log.info)

    path = _weights_path(config, arrays)
    extra = {
        "coco": str(dataset.path),
        "settings": asdict(settings),
        "n_images": result.n_images,
        "n_instances": result.n_instances,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    sha = save_weights(result.model, arch, path, extra=extra)
    context.log.info(f"wrote {path} (sha256 {sha})")

    tail = max(1, len(result.losses) // 10)
    idx = sorted({int(round(v)) for v in np.linspace(0, len(result.losses) - 1, min(10, len(result.losses)))})
    table = pd.DataFrame([{"step": i + 1, "loss": result.losses[i], **result.components[i]} for i in idx])
    metadata: dict[str, object] = {
        "loss_curve": dg.MetadataValue.json(loss_curve(result.losses)),
        "loss_table": markdown_table(table, digits=4),
        "final_loss": float(np.mean(result.losses[-tail:])),
        "first_loss": float(result.losses[0]),
        "steps": steps,
        "n_images": result.n_images,
        "n_instances": result.n_instances,
        "n_fruitlet_cluster": counts["fruitlet_cluster"],
        "n_fruitlet_other": counts["fruitlet_other"],
        "train_s": round(result.seconds, 2),
        "device": device,
        "weights_path": dg.MetadataValue.path(str(path)),
        "weights_sha256": sha,
        "arch": dg.MetadataValue.json(arch.to_dict()),
    }
    if config.val_coco_dir:
        metadata.update(_validate(result.model, config, context))
    return dg.MaterializeResult(metadata=metadata)


def _validate(
    model, config: SegmentationTrainingConfig, context: dg.AssetExecutionContext
) -> dict[str, object]:
    from smallcrop_pipelines.segmentation.coco import read_coco
    from smallcrop_pipelines.segmentation.evaluate import match_detections, total
    from smallcrop_pipelines.segmentation.maskrcnn import predict

    val = read_coco(config.val_coco_dir)
    start = time.perf_counter()
    counts = []
    for image in val.images:
        masks, labels = val.instances(image)
        dets = predict(model, val.read_image(image), score_threshold=config.val_score_threshold)
        counts.append(match_detections(dets, masks, labels))
    summary = total(counts).to_dict()
    context.log.info(f"held-out {val.path}: {json.dumps(summary)}")
    return {
        "val_images": len(val.images),
        "val_instances": val.n_instances,
        "val_precision": summary["precision"],
        "val_recall": summary["recall"],
        "val_class_accuracy": summary["class_accuracy"],
        "val": dg.MetadataValue.json(
            {**summary, "iou_threshold": 0.5, "score_threshold": config.val_score_threshold}
        ),
        "val_predict_s_per_image": round((time.perf_counter() - start) / max(1, len(val.images)), 3),
    }


SEGMENTATION_ASSETS = [segmentation_model]
