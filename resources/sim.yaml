# Resource preset "sim": as local; the capture root is written by the simulator
# (smallcrop demo). Kept separate so simulator-only settings have one place.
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
