# @package _global_
# Reacher at paper scale: the reference wrapper's 2 physics steps per env step (a step stops at
# the first that reaches the goal) and its frames (docs/lewm.md, "Env parity").
env_options:
  action_repeat: 2
  reference_frames: true
