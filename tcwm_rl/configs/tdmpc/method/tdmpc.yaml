# @package _global_
# TD-MPC (Hansen, Wang, Su 2022: TOLD) as the reference runs it from state: nicklashansen/tdmpc
# (commit f4d85ec) cfgs/default.yaml and cfgs/tasks/*.yaml, src/algorithm/tdmpc.py. Each value
# is one of TD-MPC2's options set otherwise (docs/tdmpc.md, "TD-MPC"); steps= counts agent
# steps, env_steps= the reference's unit (agent steps x action repeat).
defaults:
  - override /model: told
method:
  name: tdmpc
  eval_every_env_steps: 20000  # eval_freq, in env steps
action_repeat: auto            # tasks/*.yaml: cartpole 8; finger, walker, dog, humanoid 2; others 4
# train_steps: 500000/${action_repeat} agent steps (tasks/dog.yaml 5M, humanoid.yaml 3M env steps);
# ${tdmpc_steps:...} divides the task file's (else this) env steps by the action repeat
steps: ${tdmpc_steps:500000}
extra_iterations_high_dim: 0   # TD-MPC2's heuristic; TD-MPC's iterations are per task file
loss:
  discount: 0.99
  rho: 0.5
  consistency_coef: 2.0
  reward_coef: 0.5
  value_coef: 0.1
  entropy_coef: 0.0            # update_pi: -Q alone
  target_encoder: true         # consistency against model_target.h (EMA)
  loss_clamp: 1.0e4            # each term's .clamp(max=1e4)
  value_member_reduction: sum  # mse(Q1, target) + mse(Q2, target)
  q_scale: false
  policy_q: min                # torch.min(*Q(z, pi(z)))
  policy_horizon_reduction: sum
optim:
  lr: ${tdmpc_task:lr,1.0e-3}  # tasks/dog.yaml: 3e-4 (model/told.yaml: the resolver)
  enc_lr_scale: 1.0            # one Adam over the whole TOLD
  grad_clip: 10.0
  tau: 0.01
  policy_eps: 1.0e-8           # pi_optim: Adam's default eps
  target_update_every: 2       # update_freq
planner:                       # the search's scale is model=told's (model/told.yaml)
  momentum: 0.1
planner_schedule:
  min_std: {start: 0.5, end: 0.05, steps: 25000}   # std_schedule: linear(0.5, min_std, 25000)
  horizon: {start: 1, end: 5, steps: 25000}        # horizon_schedule: linear(1, horizon, 25000)
cost:
  q_reduction: min             # estimate_value: torch.min(*Q(z, pi(z, min_std)))
replay:
  prioritized: true            # ReplayBuffer: PER
  alpha: 0.6
  beta: 0.4
train:
  horizon: 5                   # the update's rollout (horizon), whatever the planner's is
  seed_steps: 5000
  pretrain_updates: 5000       # num_updates = seed_steps at step == seed_steps
  updates_per_step: 1.0
  frames_per_batch: episode    # collect an episode, then its episode_length updates
