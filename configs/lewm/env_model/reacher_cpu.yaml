# @package _global_
# Reacher at CPU scale: the setting of benchmarks/results/lewm_success.md's Reacher rows
# (path cost: 100%, random 34%; last-step cost: 76% and 86%; 9.6-18 min to collect and
# 9.7-22 min to train on one core, by load).
dataset:
  episodes: 300
train:
  steps: 3000
