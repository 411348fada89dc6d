# @package _global_
# TwoRoom at CPU scale: the setting of the TwoRoom rows of benchmarks/results/lewm_success.md
# (their scores and times are there). `train.steps=1500 dataset.episodes=400
# train.lr_schedule=constant train.warmup_steps=0` is a quick look of a few minutes.
dataset:
  episodes: 800
train:
  steps: 6000
  lr_schedule: cosine
  warmup_steps: 100
