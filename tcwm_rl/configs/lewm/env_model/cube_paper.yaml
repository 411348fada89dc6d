# @package _global_
# Cube at paper scale: the reference env's frames (opaque arm, full shadow map; docs/lewm.md,
# "Env parity").
env_options:
  reference_frames: true
