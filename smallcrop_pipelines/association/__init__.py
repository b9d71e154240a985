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
