# @package _global_
# CPU scale: a small TD-MPC2 that learns within minutes on 2 CPU cores.
model:
  name: cpu
  latent_dim: 64
  enc_dim: 128
  mlp_dim: 256
  num_enc_layers: 2
  num_q: 2
  num_bins: 101
  simnorm_group: 8
  num_channels: 32
  q_dropout: 0.0            # TD-MPC2 uses 0.01; the learning benchmarks ran without
batch_size: 256
planner:
  horizon: 3
  num_samples: 256
  num_elites: 32
  iterations: 4
  num_policy_samples: 16
  temperature: 0.5
  min_std: 0.05
  max_std: 2.0
  schedule: mppi
  eval_action: best         # action when evaluating: best elite | sample (TD-MPC2) | mean
