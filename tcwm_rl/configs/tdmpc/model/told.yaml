# @package _global_
# TD-MPC's TOLD (nicklashansen/tdmpc cfgs/default.yaml: latent_dim 50, enc_dim 256, mlp_dim
# 512; src/algorithm/tdmpc.py: TOLD): ELU MLPs, two scalar Q-nets, orthogonal init
# (tcwm_rl/models/told.py), and the planner and batch scale of TD-MPC's cfgs/default.yaml.
# method=tdmpc picks it. ${tdmpc_task:KEY,VALUE}: the env's cfgs/tasks/<domain>.yaml KEY
# where that file sets it (dog, humanoid: tcwm_rl/recipes/tdmpc_settings.py TDMPC_TASKS), else
# VALUE (cfgs/default.yaml's); a command-line value wins.
model:
  name: told
  latent_dim: ${tdmpc_task:latent_dim,50}   # dog, humanoid: 100
  enc_dim: 256
  mlp_dim: 512
  num_enc_layers: 2
  num_q: 2
  num_bins: 0                  # scalar reward and Q heads, trained by squared error
  simnorm_group: 8             # unused by TOLD's parts (no SimNorm)
  num_channels: 32             # pixels (method=tdmpc_pixels): pixels.yaml num_channels
  q_dropout: 0.0
  shift_pad: 4                 # RandomShiftsAug: pad int(img_size 84 / 21)
  shift_in_eval: false         # it shifts in updates only, never when planning
  conv_init: orthogonal        # orthogonal_init: convs at the ReLU gain
  parts:
    encoder: {_target_: tcwm_rl.models.told.told_encoder}
    dynamics: {_target_: tcwm_rl.models.told.told_dynamics}
    reward: {_target_: tcwm_rl.models.told.told_reward}
    value: {_target_: tcwm_rl.models.told.told_value}
    policy: {_target_: tcwm_rl.models.told.told_policy, noise_std: 0.05, noise_clip: 0.3}
batch_size: ${tdmpc_task:batch_size,512}     # dog: 2048
planner:
  horizon: 5                   # the most: horizon_schedule grows it from 1 (method=tdmpc)
  num_samples: 537             # num_samples 512 Gaussian + int(mixture_coef 0.05 x 512) = 25 policy
  num_elites: 64
  iterations: ${tdmpc_task:iterations,6}   # dog: 8, humanoid: 12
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
