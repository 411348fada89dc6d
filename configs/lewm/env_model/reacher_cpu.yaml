# @package _global_
# Reacher at CPU scale: the setting of benchmarks/results/lewm_success.md's Reacher rows
# (76% and 86%, random 34-38%; ~10-13 min to collect, 10-15 min to train on one core).
dataset:
  episodes: 300
train:
  steps: 3000
