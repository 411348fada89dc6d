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
  # the pixel encoder's options (TD-MPC2: shift_pad 3, shift_in_eval true, conv_init default)
  shift_pad: 4              # DrQ-v2's pad (pixel runs and benchmarks/pixel_representation.py used 4)
  shift_in_eval: false      # DrQ's use: shift in updates only, not when acting (TD-MPC2 shifts always)
  conv_init: orthogonal     # torch's default: conv features of cartpole frames differ by 0.002; orthogonal 0.05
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
  eval_action: sample       # action when evaluating: sample (TD-MPC2: an elite by its weight) | best | mean
  nan_cost: 0.0             # a NaN-valued candidate counts as value 0, as TD-MPC2 (inf: worst)
