# @package _global_
# TD-MPC's TOLD (nicklashansen/tdmpc cfgs/default.yaml: latent_dim 50, enc_dim 256, mlp_dim
# 512; src/algorithm/tdmpc.py: TOLD): ELU MLPs, two scalar Q-nets, orthogonal init
# (tcwm_rl/models/told.py), and the planner and batch scale of TD-MPC's cfgs/default.yaml.
# method=tdmpc picks it.
model:
  name: told
  latent_dim: 50
  enc_dim: 256
  mlp_dim: 512
  num_enc_layers: 2
  num_q: 2
  num_bins: 0                  # scalar reward and Q heads, trained by squared error
  simnorm_group: 8             # unused by TOLD's parts (no SimNorm)
  num_channels: 32
  q_dropout: 0.0
  shift_pad: 4
  shift_in_eval: false
  conv_init: orthogonal
  parts:
    encoder: {_target_: tcwm_rl.models.told.told_encoder}
    dynamics: {_target_: tcwm_rl.models.told.told_dynamics}
    reward: {_target_: tcwm_rl.models.told.told_reward}
    value: {_target_: tcwm_rl.models.told.told_value}
    policy: {_target_: tcwm_rl.models.told.told_policy, noise_std: 0.05, noise_clip: 0.3}
batch_size: 512
planner:
  horizon: 5                   # the most: horizon_schedule grows it from 1 (method=tdmpc)
  num_samples: 537             # num_samples 512 Gaussian + int(mixture_coef 0.05 x 512) = 25 policy
  num_elites: 64
  iterations: 6
  num_policy_samples: 25
  temperature: 0.5
  min_std: 0.05                # the floor std_schedule ends at
  max_std: 2.0
  schedule: mppi
  eval_action: sample          # an elite drawn by its score, no noise (eval_mode)
  nan_cost: 0.0                # value.nan_to_num_(0)
  warm_start: true
train:
  eval_episodes: 10
