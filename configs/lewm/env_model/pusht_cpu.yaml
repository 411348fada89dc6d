# @package _global_
# PushT at CPU scale: the setting of benchmarks/results/lewm_success.md's PushT rows with
# 3,000 episodes, SIGReg weight 1.0 and the 4-block predictor (docs/lewm.md, "What the PushT
# latent encodes"): LeWM's weight 0.1 leaves the block out of a 64-d latent at this data size,
# and the 2-block predictor loses it within the horizon. 3,000 episodes (9-15 min to collect)
# against 1,000: 60% over 350 tasks of three training seeds (54-66% per 50-task set; random
# 18-36%) where 1,000 gave 50% over 350 tasks of three; 36-37 min of training on one core.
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
