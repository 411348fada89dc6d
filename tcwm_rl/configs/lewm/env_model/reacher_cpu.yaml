# @package _global_
# Reacher at CPU scale: the setting of the Reacher rows of benchmarks/results/lewm_success.md
# (their scores and times are there).
dataset:
  episodes: 300
train:
  steps: 3000
