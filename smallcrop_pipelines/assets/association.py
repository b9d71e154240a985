"""The association network's training as a Dagster asset (thesis §5.2.4, §5.3.1.3).

``association_model`` simulates training and validation seasons (pairs of captures of the same
tag on different days, with the truth matches; :mod:`smallcrop_pipelines.association.dataset`),
caches them under ``OUT/association/training_set/`` (one ``.npz`` per season: a re-run with the
same seasons simulates nothing), trains the network (:func:`~smallcrop_pipelines.association.train.train`,
on CUDA when available unless ``device`` says otherwise) and writes the weights with their
sha256 beside them to ``OUT/association/association_gnn.pt``. The loss and validation curves,
the final metrics, the parameter count and the checksum are the materialisation's metadata.

The shipped default weights (``assets/association/``) were made by this asset; their model card
gives the exact configuration.
"""

import json
import time
from pathlib import Path

import dagster as dg
from pydantic import Field

from smallcrop_pipelines.resources.stores import ArrayStoreResource
from smallcrop_pipelines.stereo.disparity import FRUITLET_DEPTH_TOLERANCE, FRUITLET_WORKING_DISTANCE_M

GROUP = "association"
WEIGHTS_NAME = "association_gnn.pt"


class AssociationTrainingConfig(dg.Config):
    """Data, model and optimisation of one training run (defaults: the shipped weights')."""

    train_first_seed: int = Field(default=100, description="Seed of the first training season.")
    train_sizes: list[str] = Field(
        default=["640x480:40", "960x720:6", "1440x1080:6"],
        description=(
            "Training seasons per image size, 'WIDTHxHEIGHT:COUNT[:classical]' (classical: the classical "
            "segmenter's detections instead of the truth masks); seeds run on from train_first_seed."
        ),
    )
    val_first_seed: int = Field(default=200, description="Seed of the first validation season.")
    val_sizes: list[str] = Field(
        default=["640x480:2", "1440x1080:2"],
        description="Validation seasons per image size (as train_sizes).",
    )
    clusters_per_season: int = Field(default=4, description="Clusters (tags) per simulated season.")
    days: list[str] = Field(
        default=["2024-05-18", "2024-05-21", "2024-05-23", "2024-05-25"], description="Capture days."
    )
    disparity: str = Field(
        default="sgbm",
        description="Disparity of the simulated captures: 'sgbm' (the pipeline's default backend) or 'depth' (+ noise).",
    )
    sgbm_working_distance_m: float = Field(
        default=FRUITLET_WORKING_DISTANCE_M,
        gt=0.0,
        description="Working distance of the SGBM depth band (the pipeline's fruitlet default).",
    )
    sgbm_depth_tolerance: float = Field(
        default=FRUITLET_DEPTH_TOLERANCE,
        gt=0.0,
        lt=1.0,
        description=(
            "Relative half-width of that band. The shipped weights were trained with 0.3 m and 1/3 "
            "(the data sets before 2026-12-18; their model card)."
        ),
    )
    detector_faults: str = Field(
        default="mixed",
        description=(
            "Faults added to the truth masks (smallcrop_pipelines.association.dataset.NOISE_MODELS): "
            "'light' (misses, ±1 px masks, 3 % wrong classes), 'realistic' (also false positives, "
            "split and coarse masks, part of the cluster classified out of it, lower scores) or 'mixed' "
            "(light or realistic, chosen per capture, seeded)."
        ),
    )
    level_cycle: list[str] = Field(
        default=["default", "default", "medium", "hard"],
        description="Wind/fall/occlusion levels of season k: level_cycle[k % len] (default, medium, hard).",
    )
    dim: int = Field(default=64, description="Node feature size.")
    heads: int = Field(default=4, description="Attention heads.")
    layers: int = Field(default=6, description="Alternating self/cross attention layers.")
    sinkhorn_iters: int = Field(default=50, description="Sinkhorn iterations.")
    use_score: bool = Field(default=True, description="False: ablation 'no score feature'.")
    use_tag_flag: bool = Field(default=True, description="False: ablation 'no tag feature'.")
    simple_positional: bool = Field(
        default=False, description="True: ablation 'simple positional descriptor'."
    )
    centre_encoder: bool = Field(
        default=True,
        description="Also encode each node's tag-frame 3-D centre (False: the thesis's local features only).",
    )
    centre_prior: bool = Field(
        default=True,
        description=(
            "Add the pairwise geometric prior b + softplus(a)·exp(-softplus(w)·||c_i - c_j||²) of the tag-frame "
            "centres to the score matrix (not in the thesis; False: the score matrix of eq. 5.8 alone)."
        ),
    )
    steps: int = Field(default=4000, description="Optimisation steps.")
    batch_size: int = Field(default=16, description="Pairs per step.")
    lr: float = Field(default=2e-3, description="Peak learning rate (AdamW, cosine decay).")
    augment: bool = Field(default=True, description="False: ablation 'no augmentation'.")
    eval_every: int = Field(default=100, description="Steps between validation evaluations.")
    seed: int = Field(default=0, description="Seed of the initialisation and the augmentation.")
    device: str = Field(default="auto", description='"auto" (CUDA when available), "cpu", "cuda".')
    threads: int = Field(default=1, description="torch CPU threads while training (0: torch's default).")
    cache_dir: str = Field(
        default="", description="Training-set cache (default OUT/association/training_set)."
    )
    weights_out: str = Field(
        default="", description=f"Weights file (default OUT/association/{WEIGHTS_NAME})."
    )


def _out_root(arrays: ArrayStoreResource) -> Path | None:
    from upath import UPath

    url = UPath(arrays.url)
    if url.protocol in ("", "file", "local"):
        return Path(url.path).parent
    return None


def _curve_plot(curves: dict[str, list[float]]) -> dg.MetadataValue:
    import base64
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(8, 3), dpi=80)
    ax0.plot(curves["step"], curves["train_loss"], label="train")
    ax0.plot(curves["step"], curves["val_loss"], label="validation")
    ax0.set_xlabel("step")
    ax0.set_ylabel("loss (eq. 5.11)")
    ax0.legend()
    for key in ("val_precision", "val_recall", "val_matching_score"):
        ax1.plot(curves["step"], curves[key], label=key[4:])
    ax1.set_xlabel("step")
    ax1.set_ylim(0, 1.01)
    ax1.legend(loc="lower right")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return dg.MetadataValue.md(
        f"![curves](data:image/png;base64,{base64.b64encode(buf.getvalue()).decode()})"
    )


@dg.asset(group_name=GROUP, code_version="2", kinds={"pytorch"})
def association_model(
    context: dg.AssetExecutionContext, config: AssociationTrainingConfig, arrays: ArrayStoreResource
) -> dg.MaterializeResult:
    """Train the attentional graph association network on simulated seasons; write its weights.

    Training pairs are two captures of one tag on different days; truth matches come from the
    simulator's fruit ids; augmentation follows thesis §5.3.1.3. Metadata: loss and validation
    precision / recall / matching-score curves, final metrics, weights path, size and sha256.
    """
    from smallcrop_pipelines.association.dataset import (
        NOISE_MODELS,
        build_records,
        season_specs,
        simulator_fingerprint,
        training_pairs,
    )
    from smallcrop_pipelines.association.gnn import GNNConfig, count_parameters
    from smallcrop_pipelines.association.train import TrainConfig, resolve_device, save_weights, train

    out = _out_root(arrays)
    if out is None and not (config.cache_dir and config.weights_out):
        raise dg.Failure("association_model: OUT is not a local folder; set cache_dir and weights_out")
    cache = Path(config.cache_dir) if config.cache_dir else out / "association" / "training_set"
    weights = Path(config.weights_out) if config.weights_out else out / "association" / WEIGHTS_NAME
    if config.detector_faults not in NOISE_MODELS:
        raise dg.Failure(
            f"association_model: detector_faults must be one of {sorted(NOISE_MODELS)} "
            f"(got {config.detector_faults!r})"
        )
    noise = NOISE_MODELS[config.detector_faults]

    def specs(first: int, sizes: list[str]):
        result = []
        for entry in sizes:
            try:
                size, count, *rest = entry.split(":")
                width, height = (int(v) for v in size.lower().split("x"))
                n = int(count)
                detector = rest[0] if rest else "truth"
                if len(rest) > 1 or detector not in ("truth", "classical"):
                    raise ValueError(entry)
            except ValueError as exc:
                raise dg.Failure(
                    f"association_model: size entry {entry!r} is not 'WIDTHxHEIGHT:COUNT[:classical]'"
                ) from exc
            result += season_specs(
                first + len(result),
                n,
                n_clusters=config.clusters_per_season,
                days=config.days,
                width=width,
                height=height,
                level_cycle=config.level_cycle,
                disparity=config.disparity,
                detector=detector,
                noise=noise,
                sgbm_band=(config.sgbm_working_distance_m, config.sgbm_depth_tolerance),
            )
        return result

    start = time.perf_counter()
    train_specs = specs(config.train_first_seed, config.train_sizes)
    val_specs = specs(config.val_first_seed, config.val_sizes)
    train_recs = build_records(train_specs, cache, context.log.info)
    val_recs = build_records(val_specs, cache, context.log.info)
    data_s = time.perf_counter() - start
    pairs, val_pairs = training_pairs(train_recs), training_pairs(val_recs)
    context.log.info(
        f"training set: {len(train_recs)} captures, {len(pairs)} pairs; validation: {len(val_recs)} "
        f"captures, {len(val_pairs)} pairs ({data_s:.0f} s)"
    )
    gnn = GNNConfig(
        dim=config.dim,
        heads=config.heads,
        layers=config.layers,
        sinkhorn_iters=config.sinkhorn_iters,
        use_score=config.use_score,
        use_tag_flag=config.use_tag_flag,
        simple_positional=config.simple_positional,
        centre_encoder=config.centre_encoder,
        centre_prior=config.centre_prior,
    )
    tcfg = TrainConfig(
        steps=config.steps,
        batch_size=config.batch_size,
        lr=config.lr,
        seed=config.seed,
        augment=config.augment,
        eval_every=config.eval_every,
    )
    device = str(resolve_device(config.device))
    result = train(
        train_recs,
        pairs,
        gnn,
        tcfg,
        val_records=val_recs,
        val_pairs=val_pairs,
        device=device,
        threads=config.threads or None,
        log=context.log.info,
    )
    info = {
        "asset_config": {
            k: v for k, v in config.model_dump().items() if k not in ("cache_dir", "weights_out")
        },
        "data": {
            "train_seeds": [train_specs[0].seed, train_specs[-1].seed] if train_specs else [],
            "val_seeds": [val_specs[0].seed, val_specs[-1].seed] if val_specs else [],
            "train_sizes": config.train_sizes,
            "val_sizes": config.val_sizes,
            "clusters_per_season": config.clusters_per_season,
            "days": config.days,
            "disparity": config.disparity,
            "sgbm_band": [config.sgbm_working_distance_m, config.sgbm_depth_tolerance],
            "simulator": simulator_fingerprint(),
            "level_cycle": config.level_cycle,
            "detector_faults": config.detector_faults,
            "train_captures": len(train_recs),
            "train_pairs": len(pairs),
            "val_captures": len(val_recs),
            "val_pairs": len(val_pairs),
        },
        "train": tcfg.to_dict(),
        "device": device,
        "seconds": round(result.seconds, 1),
        "final_val": result.final,
        "curves": result.curves,
    }
    digest = save_weights(weights, result.model, info)
    context.log.info(f"{weights}: sha256 {digest}; validation {result.final}")
    return dg.MaterializeResult(
        metadata={
            "weights": str(weights),
            "sha256": digest,
            "size_bytes": weights.stat().st_size,
            "parameters": count_parameters(result.model),
            "device": device,
            "train_seconds": round(result.seconds, 1),
            "data_seconds": round(data_s, 1),
            "train_pairs": len(pairs),
            "val_pairs": len(val_pairs),
            **{f"val_{k}": float(v) for k, v in result.final.items()},
            "curves": dg.MetadataValue.json(result.curves),
            "curves_plot": _curve_plot(result.curves),
            "config": dg.MetadataValue.json(json.loads(json.dumps(config.model_dump()))),
        }
    )


ASSOCIATION_ASSETS = [association_model]
