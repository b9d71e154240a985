# Resource preset "local": replay captures from a folder, OpenCV SGBM disparities.
# Selected with SMALLCROP_ENV=local (the default). Paths come from the environment
# (SMALLCROP_CAPTURES, SMALLCROP_OUT) or the CLI's --captures/--out.
camera:
  kind: replay
disparity:
  kind: sgbm
  config: {}
segmentation:      # fruitlet detection + masks: classical | maskrcnn (config: {weights_path: ...})
  kind: classical
  config: {}
association:       # cross-day fruitlet matching: gnn (the Hungarian baseline, then the network) | hungarian
  kind: gnn
  config: {}
growth:            # Greene's model: greene (config: {growth_noise_mm: {vision: MM, caliper: MM}}: the
  kind: greene     # growth noise for a season that gives none of its own, e.g. two capture days; docs/growth.md)
  config: {}
