# @package _global_
# TwoRoom at CPU scale: the setting of benchmarks/results/lewm_success.md's TwoRoom rows
# (82% on two task sets with the path cost, 78-80% with the last-step cost, random 8-20%;
# 21.5-55 min of training on one core, by machine and load).
# `train.steps=1500 dataset.episodes=400 train.lr_schedule=constant train.warmup_steps=0` is
# a 6-minute look (60%, measured with the last-step cost).
dataset:
  episodes: 800
train:
  steps: 6000
  lr_schedule: cosine
  warmup_steps: 100
