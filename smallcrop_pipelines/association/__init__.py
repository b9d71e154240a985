"""Cross-day fruitlet association by an attentional graph neural network (thesis §5.2.4).

Pure algorithms, no Dagster: :mod:`.gnn` (the network, Sinkhorn, loss, matching — torch),
:mod:`.features` (the nodes' local features from a capture — numpy/OpenCV), :mod:`.dataset`
(training pairs from simulated seasons), :mod:`.train` (augmentation, the training loop, weights
files with checksums) and :mod:`.inference` (the pairwise matcher the ``gnn`` associator uses).

Importing this package imports no torch; :data:`DEFAULT_WEIGHTS` is the shipped weights file.
"""

from pathlib import Path

#: The shipped default weights (top-level ``assets/association/``; see its MODEL_CARD.md).
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "assets" / "association" / "association_gnn.pt"
#: Default match threshold of the gnn associator (mutual best pairs with ``P`` above it are kept).
DEFAULT_MATCH_THRESHOLD = 0.2
#: Default pair rule of the gnn associator (:data:`~.inference.PAIR_RULES`): any class.
DEFAULT_PAIR_RULE = "all"
#: Tight gate of the geometric anchors (metres, tag frame), set from the rig and the crop, not
#: fitted to any benchmark seed. An anchor must be (1) wider than the distance a fruitlet's
#: measured centre moves between two captures when nothing went wrong, and (2) narrower than the
#: distance to any other fruitlet's centre, so that a pair inside it cannot be two fruit.
#:
#: (1) The budget of an undisturbed fruitlet, per capture pair up to a week apart:
#:   * growth: 0.3–0.55 mm a day in diameter in the thinning window, ≤ 3.9 mm in 7 days; the
#:     fruit's centre moves away from its pedicel by about half of that, ≤ 1.9 mm (the measured
#:     centre is the fruit's, not its visible surface's, which would also move with the camera's
#:     viewing direction: :mod:`~smallcrop_pipelines.fruitlets.centres`);
#:   * sway relative to the tag (the plant's sway moves the tag too): ~0.5 mm per axis and day
#:     (the simulator's default, ``FRUIT_MOVE_STD_M``), so the difference of two days is ~0.7 mm
#:     per axis, ≤ 2 mm in 3-D at two sigma;
#:   * stereo: depth noise σ_Z = Z² σ_d / (f B) with f = 1750 px, B = 6 cm and σ_d ≈ 0.25 px of
#:     SGBM is 0.1 mm at 0.2 m and 0.3 mm at 0.35 m; the median over a mask averages much of it,
#:     but which pixels are valid changes with occlusion, and the tag pose's own error (~1° at
#:     1–3 cm from the tag) adds ~0.5 mm: ≤ 1 mm together per capture, for each of the two;
#:   added in quadrature: √(1.9² + 2² + 1² + 1²) ≈ 3.1 mm.
#: (2) Two fruitlets of a cluster at most touch: their centres are at least a diameter apart, and
#:   the smallest fruitlets of the window are 4.5 mm across.
#: 4 mm lies between the two. (2) is what keeps anchors right; (1) only sets how many pairs they
#: cover (fruit that sway more are left to the network). The Hungarian baseline's gate (8 mm) is
#: wider than (2): it also pairs a fruit with its neighbour when its own partner is missing.
ANCHOR_GATE_M = 0.004
#: Centre gate of the network's pairs in the ``gnn`` associator's default combination
#: (``baseline+gnn`` in the benchmark): the anchors are then the Hungarian baseline as the pipeline
#: runs it — its 8 mm gate, then its reprojection stage for fruit whose depth failed — and the
#: network's mutual best pairs fill in among the detections left, within this gate. What the
#: baseline leaves is a fruit that is gone, one whose partner's depth is off by more than 8 mm
#: with a trusted disparity, or one that moved. A narrower gate cost the hard setting (fruit that
#: swayed far) for a little elsewhere; a wider one let in more wrong pairs in all three (15 mm is
#: about two fruitlet diameters). Chosen on the development seeds (300–309 at the default
#: setting and 302–309 hard, truth masks with a detector's faults; 300–301 and 304–309 with the
#: classical segmenter's detections; shipped weights, threshold 0.2), matching score
#: default / hard / classical: gate 10 mm 99.2 / 93.1 / 98.5 %, **15 mm 98.8 / 95.2 / 98.2 %**,
#: 30 mm 98.6 / 94.5 / 97.3 %; the combination before (4 mm anchors, the network, then the
#: reprojection stage, 30 mm) 98.4 / 91.7 / 97.0 %; the Hungarian baseline 98.8 / 85.2 / 98.9 %.
FILL_GATE_M = 0.015
