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
