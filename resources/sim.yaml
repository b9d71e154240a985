# Resource preset "sim": as local; the capture root is written by the simulator
# (smallcrop demo). Kept separate so simulator-only settings have one place.
camera:
  kind: replay
disparity:
  kind: sgbm
  config: {}
