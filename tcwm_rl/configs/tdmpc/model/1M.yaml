# @package _global_
# TD-MPC2's 1M model exactly as the reference (tdmpc2/common/__init__.py: MODEL_SIZE,
# tdmpc2/config.yaml): its widths, Q-ensemble, dropout and planner; docs/tdmpc.md lists each item.
model:
  name: 1M
  latent_dim: 128
  enc_dim: 256
  mlp_dim: 384
  num_enc_layers: 2
  num_q: 2
  num_bins: 101
  simnorm_group: 8
  num_channels: 32
  q_dropout: 0.01
  shift_pad: 3              # the pixel encoder's: TD-MPC2's (common/layers.py: conv, ShiftAug)
  shift_in_eval: true
  conv_init: default
batch_size: 256
planner:
  horizon: 3
  num_samples: 512
  num_elites: 64
  iterations: 6             # + extra_iterations_high_dim when action_dim >= 20
  num_policy_samples: 24
  temperature: 0.5
  min_std: 0.05
  max_std: 2.0
  schedule: mppi
  eval_action: sample       # an elite drawn by its weight (Gumbel-max), no noise: tdmpc2.py: _plan
  nan_cost: 0.0             # a NaN value counts 0: tdmpc2.py: _plan (value.nan_to_num(0))
train:
  eval_episodes: 10         # tdmpc2/config.yaml: eval_episodes
