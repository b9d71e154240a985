"""The simulator that feeds every pipeline (pure code: no Dagster import).

Modules (import them directly; this package imports nothing heavy):

* :mod:`~smallcrop_pipelines.sim.scene` — the ``scene.yaml`` format (CONTRACTS.md §4): value
  objects, :func:`load_scene` / :func:`save_scene`, scene ``truth.csv``.
* :mod:`~smallcrop_pipelines.sim.texture` — procedural 3-D surface texture for stereo matching.
* :mod:`~smallcrop_pipelines.sim.apriltag` — tag36h11 patterns in the detector's orientation,
  and a pupil_apriltags detector that is safe to delete.
* :mod:`~smallcrop_pipelines.sim.render` — the ray-casting stereo renderer (RGB pair, depth,
  shuffled instance masks, kind masks).
* :mod:`~smallcrop_pipelines.sim.generate` — random plant scenes and simulated capture roots.
* :mod:`~smallcrop_pipelines.sim.shapes`, :mod:`~smallcrop_pipelines.sim.geometry` — mesh
  primitives and rigid-transform helpers.
"""
