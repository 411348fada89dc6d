# @package _global_
# PushT at CPU scale: the setting of the PushT rows of benchmarks/results/lewm_success.md
# (their scores, times and the comparisons behind each value are there and in docs/lewm.md):
# 3,000 episodes, SIGReg weight 1.0 (more weight keeps the block in the 64-d latent) and a
# 4-block predictor (2 blocks lose the block within the horizon).
dataset:
  episodes: 3000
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
