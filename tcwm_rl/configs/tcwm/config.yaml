# TC-WM recipe (recipes/tcwm.py): collect (or reuse) the same offline dataset as LeWM, embed
# every frame once with a frozen visual encoder (cached next to the dataset), train the
# task-centric projection + dynamics, then evaluate goal-image planning with the shared CEM.
# `model=` picks a scale: cpu (default) or paper (frozen DINOv2 ViT-S/14, latent 256; GPU).
defaults:
  - _self_
  - model: cpu               # after _self_: a scale's values (paper: lr, steps) replace the ones below

recipe: tcwm                 # which world model the shared goal-recipe code builds
env: tworoom                 # a goal env: tworoom | pusht | reacher | cube (cube renders ~5 steps/s on CPU: GPU scale)
seed: 1
device: auto                 # auto | cpu | cuda
num_threads: 2
compile: false               # true: torch.compile each world-model part (nn.Module.compile; checkpoints unchanged):
                             # for the GPU; on CPU compiling the first update takes minutes
output_dir: runs/tcwm/${env}-${model.name}-${model.projection}-s${seed}   # the run folder
resume: false
env_options: {}              # keyword arguments of the goal env's constructor (tcwm_rl/envs/<env>.py) for collecting
                             # and evaluating; a dataset recorded with other options is refused
progress: true
distributed:                 # under torchrun --nproc_per_node=N (loops/distributed.py); one process ignores it
  backend: auto              # auto (nccl on CUDA, gloo on CPU) | gloo | nccl
  timeout_s: 1800            # a collective waiting longer for a silent rank fails (and torchrun ends the rest)

dataset:                     # the same datasets as LeWM (a dataset made once serves both)
  path: null
  episodes: 400
  episode_steps: 20
  frame_skip: 5
  policy: null
  seed: 0
  workers: 1                 # collection processes when the dataset is collected (tcwm-collect workers=N)
  on_device: auto            # auto: the training rows on a CUDA device when they take at most 40% of its free
                             # memory (no host copy per batch); false: in host memory, memory-mapped
  holdout: 0.1

loss:
  dyn_z_coef: 1.0            # L_dyn^z: latent dynamics
  dyn_s_coef: 1.0            # L_dyn^s: next proprio from the predicted latent
  align_coef: 0.1            # lambda_align: InfoNCE(z^s, proprio); 0 = the no-alignment ablation
  rec_coef: 1.0              # lambda_rec: reconstruct the frozen embedding; 0 = no reconstruction
  temperature: 0.01
  stop_grad_target: true
  negatives: global          # InfoNCE under torchrun: global (every rank's batch, all-gathered) | local (this rank's)

optim:
  lr: 1.0e-3
  weight_decay: 1.0e-3
  projection_lr: null        # the projection map's lr (null: lr); a patch grid wants less, e.g. 5e-5

train:                       # the offline loop's settings (as configs/lewm/config.yaml's train:)
  steps: 1500                # gradient updates; or null and set epochs (one of the two, never both)
  epochs: null               # passes over the training windows: epochs x floor(windows / batch_size) updates
  epoch_unit: auto           # an epoch's windows: one per env step (LeWM's clips) | model_steps | auto (configs/lewm)
  log_every: 100
  check_every: auto           # host reads of the loss terms: auto, 1 on CPU, log_every on GPU (configs/lewm)
  checkpoint_every: 500
  keep_checkpoints: 2        # newest checkpoints kept (>= 1; 2: one to continue from if the newest is damaged)
  grad_clip: 1.0
  lr_schedule: constant       # constant | cosine (to 0 at the last update) | warmup_cosine (LeWM's)
  warmup_steps: 0            # lr warm-up over the first updates; or 0 and set warmup_fraction
  warmup_fraction: 0.0       # warm-up of max(1, int(fraction x updates))
  schedule_interval: step    # step | epoch: how often the lr schedule advances
  precision: fp32            # fp32 | bf16 (autocast on the device, fp32 weights)

model:
  dynamics_ensemble: 1       # K > 1: K predictors, each its own init, as one (modules/ensemble.py: DynamicsEnsemble): their
                             # mean predicts, each trains on its own share of a batch; tcwm-diagnose reads their disagreement
  parts:                     # the world model's parts; each `_target_` is called with its other keys plus size (a
                             # TCWMModelSize) and embed_dim + proprio_dim (projection), action_dim (predictor),
                             # embed_dim (decoder) or proprio_dim (proprio_head); it returns an nn.Module
    projection: {_target_: tcwm_rl.models.tcwm.tcwm_projection}    # (embedding, proprio) -> latent
    predictor: {_target_: tcwm_rl.models.lewm.window_predictor}    # windows of latent, action -> next latent
    decoder: {_target_: tcwm_rl.models.tcwm.tcwm_decoder}          # latent -> embedding_reconstruction
    proprio_head: {_target_: tcwm_rl.models.tcwm.tcwm_proprio_head} # latent -> proprio_prediction

uncertainty_penalty: 0.0     # > 0: the planner's cost + this x the dynamics ensemble's disagreement along each
                             # imagined path (needs model.dynamics_ensemble >= 2; planners/costs.py: UncertaintyPenalty)
cost:                        # the planner's goal cost: called with its keys, plus the proprio head when weighted
  _target_: tcwm_rl.planners.GoalLatentCost
  proprio_weight: 0.0        # > 0 adds ||proprio_head(z_T) - goal_proprio||^2 to the goal cost
  every_step: false          # true: mean goal distance over the horizon instead of the last step's

proposal:                    # the planner's candidate proposal (tcwm_rl/planners/proposals.py): called with its keys
  _target_: tcwm_rl.planners.GaussianProposal

eval:
  episodes: 50
  goal_offset: 25
  budget: 50
  num_envs: 10
  videos: 3
  seed: 0                    # seeds the task draw
  task_source: heldout       # heldout: random states of held-out episodes | dataset: random rows of the whole
                             # dataset (LeWM's reference protocol, model=paper)
  receding_horizon: 1        # blocks of each plan executed before the next solve (the reference: 5)
  history: null              # observed frames a plan starts from; null: the model's window (the reference: 1)
  tasks_dataset: null        # null: tasks from the training dataset; a dataset folder (same env, image size,
                             # frame skip): from it instead

logger:
  backend: csv               # csv | wandb | tensorboard | mlflow (each but csv needs its extra)
  wandb_mode: offline
  project: tcwm_rl

hydra:                       # hydra's record of a run (.hydra/) goes into its run folder; in a sweep (-m) each run into its own
  run: {dir: "${output_dir}"}
  sweep: {dir: "runs/tcwm/multirun/${now:%Y-%m-%d_%H-%M-%S}", subdir: "${tcwm_abspath:${output_dir}}"}
  job: {chdir: false, name: tcwm}
