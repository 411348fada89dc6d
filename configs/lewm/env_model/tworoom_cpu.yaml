# @package _global_
# TwoRoom at CPU scale: the setting of benchmarks/results/lewm_success.md's TwoRoom rows
# (78-82% with the path cost, random 8-20%; ~20 min of training on an idle core).
# `train.steps=1500 dataset.episodes=400 train.lr_schedule=constant train.warmup_steps=0` is
# a 6-minute look (60%).
dataset:
  episodes: 800
train:
  steps: 6000
  lr_schedule: cosine
  warmup_steps: 100
