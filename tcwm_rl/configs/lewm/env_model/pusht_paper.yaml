# @package _global_
# PushT at paper scale: the reference env's action scale and frames (stable-worldmodel's
# swm/PushT: the PD target moves 100 px per unit action; its goal zone and resize), so that its
# released data and checkpoints meet the env they were recorded in (docs/lewm.md, "Env parity").
# Ours clips the PD target to the walls, the reference does not.
env_options:
  max_delta: 100.0
  reference_frames: true
