# TD-MPC2 / TD-MPC recipe (recipes/tdmpc.py). Every number of the recipe lives here.
# `method=` picks the method: tdmpc2 (default) or tdmpc (TD-MPC / TOLD as nicklashansen/tdmpc,
# method/tdmpc.yaml). `model=` picks a size and the matching planner/batch scale: cpu (default,
# minutes on 2 CPU cores) or TD-MPC2's 1M / 5M / 19M / 48M / 317M (GPU scale), each exactly the
# reference; method=tdmpc picks model=told.
defaults:                    # _self_ first: a model= size file may set train.* too (its eval episodes)
  - _self_
  - model: cpu
  - method: tdmpc2           # after model: a method sets its planner and batch over the size's
  - planner: mpc             # how the agent acts: mpc (search) | policy (the policy prior alone)

env: dmc/cartpole-swingup    # dmc/<domain>-<task> | mw/<task>-v3 | a gymnasium id; multi-task (obs=state):
                             # a list [dmc/walker-walk,dmc/cheetah-run] or mw/mt10 (Meta-World's MT10)
task_dim: 96                 # multi-task: the task embedding's width (TD-MPC2's task_dim)
obs: state                   # state | pixels | state+pixels (dm_control: the state vector and the camera's
                             # stacked frames, one encoder each, summed into one latent)
action_repeat: 2             # physics steps per agent step; auto: TD-MPC's per-task value
image_size: 64
video_size: 256              # evaluation videos: height = width (obs=state: a camera that follows the body;
                             # obs=pixels: the observation's camera, shrunk to image_size for the policy)
frame_stack: 3
camera: null                 # dm_control, obs=pixels | state+pixels: the observation's camera, a name or an index;
                             # null: the domain's default (quadruped: camera 2, for state+pixels egocentric)
seed: 1
steps: 100000                # agent steps, collected exactly: TD-MPC2's unit (its steps, eval_freq, seed_steps);
                             # physics (env) steps = steps x action_repeat
env_steps: null              # set: steps = env_steps / action_repeat (TD-MPC's unit, env steps)
episodic: false              # true: a termination head, in the TD target and planning (tasks that can end early)
extra_iterations_high_dim: 2 # added to planner.iterations when action_dim >= 20 (TD-MPC2's heuristic)
checkpoint: null             # an official TD-MPC2 checkpoint (.pt) to evaluate with eval_only=true: single-task,
                             # or multi-task (mt30 / mt80) evaluated on env's task
task_set: null               # a multi-task checkpoint's task list, to find env's task index: mt30 | mt80 |
                             # [name, ...] in its order; null: mt30 or mt80 by the checkpoint's number of tasks
device: auto                 # auto | cpu | cuda
num_threads: 2               # torch CPU threads
compile: false               # true: torch.compile each world-model part (nn.Module.compile; checkpoints unchanged):
                             # for the GPU; on CPU compiling the first update takes minutes
env_workers: 1               # > 1: the training data from this many envs, each its own process (TorchRL's ParallelEnv,
                             # worker i seeded seed + i), the planner acting for all in one call; single-task envs
output_dir: runs/tdmpc/${tcwm_slug:${env}}-${obs}-s${seed}   # the run folder ("/" in env becomes "_")
resume: false
eval_only: false            # true: evaluate output_dir's checkpoint (train.eval_episodes episodes,
                             # planner and random), write eval_checkpoint.json; trains nothing
progress: true

model:
  dynamics_ensemble: 1       # K > 1: K dynamicss, each its own init, as one (modules/ensemble.py: DynamicsEnsemble): their
                             # mean predicts, each trains on its own share of a batch; tcwm-diagnose reads their disagreement
  parts:                     # the world model's parts; each `_target_` is called with its other keys plus
                             # size (the widths of model=, a TDMPCModelSize) and obs_shape (encoder) or action_dim
                             # (the rest), and returns an nn.Module (wrapped with the part's TensorDict keys) or a
                             # TensorDictModule: model.parts.encoder._target_=my_pkg.MyEncoder (docs/tdmpc.md)
    encoder: {_target_: tcwm_rl.models.tdmpc.tdmpc_encoder}
    dynamics: {_target_: tcwm_rl.models.tdmpc.tdmpc_dynamics}
    reward: {_target_: tcwm_rl.models.tdmpc.tdmpc_reward}
    value: {_target_: tcwm_rl.models.tdmpc.tdmpc_value}
    policy: {_target_: tcwm_rl.models.tdmpc.tdmpc_policy}

uncertainty_penalty: 0.0     # > 0: the planner's cost + this x the dynamics ensemble's disagreement along each
                             # imagined path (needs model.dynamics_ensemble >= 2; planners/costs.py: UncertaintyPenalty)
cost:                        # the planner's cost: called with world_model and discount
  _target_: tcwm_rl.planners.RewardValueCost
  q_reduction: avg           # the terminal Q of two drawn Q-nets: avg (TD-MPC2) | min (TD-MPC)

planner:                     # the search (model= sets its scale; docs/planner.md)
  momentum: 0.0              # TD-MPC's MPPI: mean = momentum x last + (1 - momentum) x elites'

planner_schedule:            # TD-MPC's schedules over agent steps, {start, end, steps}; null: fixed
  min_std: null              # planner.min_std (the refitted std's floor)
  horizon: null              # planner.horizon, as int(min(planner.horizon, value))

replay:
  prioritized: false         # true: TorchRL's prioritised slice sampler (TD-MPC's PER)
  alpha: 0.6
  beta: 0.4

proposal:                    # the planner's candidate proposal (tcwm_rl/planners/proposals.py): called with its keys
  _target_: tcwm_rl.planners.GaussianProposal

loss:
  discount: auto             # auto: TD-MPC2's episode-length rule, clipped to [0.95, 0.995]
  rho: 0.5
  consistency_coef: auto     # auto: 20 (TD-MPC2); at model=cpu with obs=pixels 2 (TD-MPC1)
  termination_coef: 1.0      # the termination head's BCE (episodic=true)
  reward_coef: 0.1
  value_coef: 0.1
  entropy_coef: 1.0e-4
  # TD-MPC's settings of the same loss (method/tdmpc.yaml; objectives/tdmpc.py: TDMPCLoss)
  target_encoder: false      # consistency against an EMA target encoder
  loss_clamp: null           # clamp each slice's term sums (TD-MPC: 1e4)
  value_member_reduction: mean   # over the Q-nets: mean | sum
  q_scale: true              # the policy's Q divided by the running Q scale
  policy_q: avg              # the policy's Q of two drawn Q-nets: avg | min
  policy_horizon_reduction: mean # over the policy term's steps: mean | sum
  # what shapes the latent besides reward and value (TD-MPC's Figure 10), weighed by consistency_coef:
  # consistency (both methods) | reconstruction (a decoder of the state: model.parts.decoder, by default
  # the encoder's layout's) | contrastive (InfoNCE of predicted vs encoded next latents) | none
  latent_objective: consistency
  contrastive_temperature: 0.1   # contrastive's InfoNCE temperature (cosine similarities)

optim:
  lr: 3.0e-4
  enc_lr_scale: 0.3
  grad_clip: 20.0
  tau: 0.01
  policy_eps: 1.0e-5         # the policy Adam's eps
  target_update_every: 1     # target networks' EMA every this many updates

train:                       # every count in agent steps, as steps
  seed_steps: auto           # random actions first; auto: max(1000, 5 x episode length), TD-MPC2's rule
  pretrain_updates: auto     # updates after seeding; auto: one per seed step
  updates_per_step: 1.0      # per agent step
  frames_per_batch: 4        # per collector batch and env worker; episode: one episode per batch (TD-MPC)
  horizon: auto              # the update's slice length; auto: planner.horizon
  eval_every: auto           # auto: method.eval_every_env_steps / action_repeat, else
                             # min(5000, steps // 4), so a short run has a curve
  eval_episodes: 5
  checkpoint_every: 5000
  keep_checkpoints: 2        # newest checkpoints kept (>= 1; 2: one to continue from if the newest is damaged)
  video_episodes: 1
  log_every: 500
  check_every: auto          # updates between two host reads of the loss terms (NaN/inf check); auto: 1 on CPU,
                             # log_every on GPU (the updates between issue no host sync)
  buffer_capacity: auto      # auto: steps + 1 (every agent step of the run), at most 1M (TD-MPC2's buffer_size)

logger:
  backend: csv               # csv | wandb | tensorboard | mlflow (each but csv needs its extra)
  wandb_mode: offline        # offline | online
  project: tcwm_rl

hydra:                       # hydra's record of a run (.hydra/) goes into its run folder; in a sweep (-m) each run into its own
  run: {dir: "${output_dir}"}
  sweep: {dir: "runs/tdmpc/multirun/${now:%Y-%m-%d_%H-%M-%S}", subdir: "${tcwm_abspath:${output_dir}}"}
  job: {chdir: false, name: tdmpc}
