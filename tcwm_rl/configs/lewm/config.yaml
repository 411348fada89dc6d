# LeWM recipe (recipes/lewm.py): collect (or reuse) an offline dataset, train the JEPA world
# model on it, then evaluate goal-image planning with CEM. Every number lives here.
# `model=` picks a scale: cpu (default, minutes on 2 CPU cores) or paper (LeWM's ViT-tiny at
# 224 px, 6-layer predictor, CEM 300/30/30; GPU scale). `env=` picks a goal env (env/); at a
# scale with a file env_model/<env>_<model>.yaml, that file's settings (the ones its benchmark
# rows measured) replace the values below. Command-line overrides win over all of them.
defaults:
  - _self_
  - model: cpu
  - env: tworoom             # tworoom | pusht | reacher | cube (cube renders ~5 steps/s on CPU: GPU scale)
  - optional env_model: ${env}_${model}

recipe: lewm                 # which world model the shared goal-recipe code builds (recipes/evaluate.py reads it)
seed: 1
device: auto                 # auto | cpu | cuda
num_threads: 2               # torch CPU threads
compile: false               # true: torch.compile each world-model part (nn.Module.compile; checkpoints unchanged):
                             # for the GPU; on CPU compiling the first update takes minutes
output_dir: runs/lewm/${env}-${model.name}-s${seed}   # the run folder
resume: false
env_options: {}              # keyword arguments of the goal env's constructor (tcwm_rl/envs/<env>.py) for collecting
                             # and evaluating (+env_options.<name>=<value> adds one); a dataset recorded with other
                             # options is refused; model=paper: the reference env's (env_model/<env>_paper.yaml)
checkpoint: null             # with eval_only=true: a LeWM checkpoint the reference saved (its weights .pt, or
eval_only: false             # the folder with its config.json), evaluated on this env's dataset and protocol;
                             # nothing trained (a run of ours: tcwm-evaluate run=DIR)
progress: true
distributed:                 # under torchrun --nproc_per_node=N (loops/distributed.py); one process ignores it
  backend: auto              # auto (nccl on CUDA, gloo on CPU) | gloo | nccl
  timeout_s: 1800            # a collective waiting longer for a silent rank fails (and torchrun ends the rest)

model:
  dynamics_ensemble: 1       # K > 1: K predictors, each its own init, as one (modules/ensemble.py: DynamicsEnsemble): their
                             # mean predicts, each trains on its own share of a batch; tcwm-diagnose reads their disagreement
  parts:                     # the world model's parts; each `_target_` is called with its other keys plus size (the
                             # widths of model=, a LeWMModelSize) and, for the predictor, action_dim (one action block);
                             # it returns an nn.Module (wrapped with the part's keys) or a TensorDictModule
    encoder: {_target_: tcwm_rl.models.lewm.lewm_encoder}          # pixels -> latent
    predictor: {_target_: tcwm_rl.models.lewm.window_predictor}    # windows of latent, action -> next latent

uncertainty_penalty: 0.0     # > 0: the planner's cost + this x the dynamics ensemble's disagreement along each
                             # imagined path (needs model.dynamics_ensemble >= 2; planners/costs.py: UncertaintyPenalty)
cost:                        # the planner's goal cost: called with its keys (every_step comes with model=)
  _target_: tcwm_rl.planners.GoalLatentCost

proposal:                    # the planner's candidate proposal (tcwm_rl/planners/proposals.py): called with its keys
  _target_: tcwm_rl.planners.GaussianProposal

dataset:
  path: null                 # null: runs/datasets/<env>-<image_size>px-fs<frame_skip>-n<episodes>-s<seed>[-<policy>]
  episodes: 400              # collected when the folder does not hold a complete dataset
  episode_steps: 20          # model steps per episode (x frame_skip env steps)
  frame_skip: 5              # env actions per model step, concatenated (LeWM)
  policy: null               # null: the env's default collection policy
  seed: 0
  workers: 1                 # collection processes when the dataset is collected (tcwm-collect workers=N)
  on_device: auto            # auto: the training rows on a CUDA device when they take at most 40% of its free
                             # memory (no host copy per batch); false: in host memory, memory-mapped
  holdout: 0.1               # fraction of episodes held out for evaluation
  normalize_actions: false   # true (model=paper, LeWM's reference): train and plan on action blocks z-scored by
                             # the dataset's per-dimension mean / std over all its rows (kept in the checkpoint);
                             # false: raw actions in [-1, 1]

loss:
  sigreg_weight: 0.1         # lambda of SIGReg (LeWM's training config: 0.09, model=paper)
  num_projections: 1024
  num_knots: 17
  rollout_weight: 0.0        # > 0: also train on the predictor's own rollout from the first frame
                             # (MSE at steps 2 ... history; not in LeWM, which is one step ahead;
                             # measured in docs/lewm.md)

optim:
  lr: 1.0e-3
  weight_decay: 1.0e-3

train:
  steps: 1500                # gradient updates; or null and set epochs (one of the two, never both)
  epochs: null               # passes over the training windows: epochs x floor(windows / batch_size) updates
  epoch_unit: auto           # an epoch's windows: env_steps, one starting at every env step (LeWM's clips:
                             # frame_skip x as many) | model_steps, the distinct windows the sampler draws |
                             # auto: model_steps on a dataset imported with every block phase, else env_steps
  log_every: 100
  check_every: auto           # updates between two host reads of the loss terms (NaN/inf check); auto: 1 on CPU,
                             # log_every on GPU (the updates between issue no host sync)
  checkpoint_every: 500
  keep_checkpoints: 2        # newest checkpoints kept (>= 1; 2: one to continue from if the newest is damaged)
  grad_clip: 1.0             # gradient-norm clip (0: off)
  lr_schedule: constant       # constant | cosine (to 0 at the last update) | warmup_cosine (LeWM's: from lr 0
                             # linearly over the warm-up, then cosine to 0; docs/lewm.md)
  warmup_steps: 0            # lr warm-up over the first updates; or 0 and set warmup_fraction
  warmup_fraction: 0.0       # warm-up of max(1, int(fraction x updates)) (LeWM: 0.01)
  schedule_interval: step    # step: the schedule advances every update | epoch: once per epoch (LeWM's config
                             # says epoch, its code steps every batch; docs/lewm.md)
  precision: fp32            # fp32 | bf16 (autocast on the device, fp32 weights; slow on CPUs without bf16 units)

eval:
  episodes: 50               # LeWM protocol: 50 episodes
  goal_offset: 25            # env steps from start to goal in the same held-out episode
  budget: 50                 # env steps per episode
  num_envs: 10               # envs planned for in one batch
  videos: 3
  seed: 0                    # seeds the task draw (model=paper: the reference's 42)
  task_source: heldout       # heldout: random states of held-out episodes (ours) | dataset: random rows of the
                             # whole dataset, goal in the same episode (LeWM's reference, model=paper)
  receding_horizon: 1        # blocks of each plan executed before the next solve (ours: 1, a solve per
                             # block; the reference: 5 of 5, model=paper)
  history: null              # observed frames a plan starts from; null: the model's window (3: ours; the
                             # reference: 1, model=paper)
  tasks_dataset: null        # null: tasks from the training dataset; a dataset folder (same env, image size,
                             # frame skip): from it instead

logger:
  backend: csv               # csv | wandb | tensorboard | mlflow (each but csv needs its extra)
  wandb_mode: offline        # offline | online
  project: tcwm_rl

hydra:                       # hydra's record of a run (.hydra/) goes into its run folder; in a sweep (-m) each run into its own
  run: {dir: "${output_dir}"}
  sweep: {dir: "runs/lewm/multirun/${now:%Y-%m-%d_%H-%M-%S}", subdir: "${tcwm_abspath:${output_dir}}"}
  job: {chdir: false, name: lewm}
