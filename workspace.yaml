# `dagster dev` from the repository root loads this code location.
# Paths: SMALLCROP_CAPTURES (capture root), SMALLCROP_OUT (output root), SMALLCROP_ENV (preset).
# `smallcrop ui --out OUT` sets them (and DAGSTER_HOME=OUT/.dagster) for you.
load_from:
  - python_module:
      module_name: smallcrop_pipelines.definitions
      location_name: smallcrop
