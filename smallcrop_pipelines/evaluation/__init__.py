"""Evaluation of pipeline outputs against the simulator's truth (pure pandas/numpy/scipy; no Dagster).

* :mod:`~smallcrop_pipelines.evaluation.fruitlets` — fruitlet detection, sizing, tracks and
  growth (thesis ch. 5, Tables 5.1–5.3) against ``TRUTH/fruitlets.csv`` (CONTRACTS.md §5).

The truth lives outside the capture root and is read here only: no pipeline imports this package.
"""
