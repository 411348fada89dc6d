# @package _global_
# TD-MPC2's 5M model with the paper's planner (512 samples, 64 elites, 6 iterations).
model:
  name: 5M
  latent_dim: 512
  enc_dim: 256
  mlp_dim: 512
  num_enc_layers: 2
  num_q: 5
  num_bins: 101
  simnorm_group: 8
  num_channels: 32
batch_size: 256
planner:
  horizon: 3
  num_samples: 512
  num_elites: 64
  iterations: 6
  num_policy_samples: 24
  temperature: 0.5
  min_std: 0.05
  max_std: 2.0
  schedule: mppi
  eval_action: best         # action when evaluating: best elite | sample (TD-MPC2) | mean
