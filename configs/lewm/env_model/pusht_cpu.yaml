# @package _global_
# PushT at CPU scale: the setting of benchmarks/results/lewm_success.md's PushT rows with
# SIGReg weight 1.0 and the 4-block predictor (docs/lewm.md, "What the PushT latent encodes"):
# LeWM's weight 0.1 leaves the block out of a 64-d latent at this data size, and the 2-block
# predictor loses it within the horizon. 50% over 300 tasks of two training seeds (44-60% per
# 50-task set; random 28-32%); 47.7-53 min of training on one loaded core.
dataset:
  episodes: 1000
loss:
  sigreg_weight: 1.0
model:
  predictor_depth: 4
  predictor_dim: 128
  predictor_mlp_dim: 512
train:
  steps: 6000
  lr_schedule: cosine
  warmup_steps: 100
