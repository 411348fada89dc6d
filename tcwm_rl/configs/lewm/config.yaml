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
output_dir: runs/lewm/${env}-${model.name}-s${seed}   # the run folder
resume: false
progress: true

model:
  parts:                     # the world model's parts; each `_target_` is called with its other keys plus size (the
                             # widths of model=, a LeWMModelSize) and, for the predictor, action_dim (one action block);
                             # it returns an nn.Module (wrapped with the part's keys) or a TensorDictModule
    encoder: {_target_: tcwm_rl.models.lewm.lewm_encoder}          # pixels -> latent
    predictor: {_target_: tcwm_rl.models.lewm.window_predictor}    # windows of latent, action -> next latent

cost:                        # the planner's goal cost: called with its keys (every_step comes with model=)
  _target_: tcwm_rl.planners.GoalLatentCost

dataset:
  path: null                 # null: runs/datasets/<env>-<image_size>px-fs<frame_skip>-n<episodes>-s<seed>[-<policy>]
  episodes: 400              # collected when the folder does not hold a complete dataset
  episode_steps: 20          # model steps per episode (x frame_skip env steps)
  frame_skip: 5              # env actions per model step, concatenated (LeWM)
  policy: null               # null: the env's default collection policy
  seed: 0
  holdout: 0.1               # fraction of episodes held out for evaluation

loss:
  sigreg_weight: 0.1         # lambda of SIGReg (LeWM: 0.09-0.1)
  num_projections: 1024
  num_knots: 17
  rollout_weight: 0.0        # > 0: also train on the predictor's own rollout from the first frame
                             # (MSE at steps 2 ... history; not in LeWM, which is one step ahead;
                             # measured in docs/lewm.md)

optim:
  lr: 1.0e-3
  weight_decay: 1.0e-3

train:
  steps: 1500                # gradient updates
  log_every: 100
  checkpoint_every: 500
  grad_clip: 1.0
  lr_schedule: constant       # constant | cosine (to 0 at train.steps)
  warmup_steps: 0            # linear lr warm-up over the first updates

eval:
  episodes: 50               # LeWM protocol: 50 episodes
  goal_offset: 25            # env steps from start to goal in the same held-out episode
  budget: 50                 # env steps per episode
  num_envs: 10               # envs planned for in one batch
  videos: 3
  seed: 0
  tasks_dataset: null        # null: tasks from the training dataset's held-out episodes; a dataset folder
                             # (same env, image size, frame skip): from its held-out episodes instead

logger:
  backend: csv               # csv | wandb | tensorboard | mlflow (each but csv needs its extra)
  wandb_mode: offline        # offline | online
  project: tcwm_rl

hydra:                       # hydra's record of a run (.hydra/) goes into its run folder; in a sweep (-m) each run into its own
  run: {dir: "${output_dir}"}
  sweep: {dir: "runs/lewm/multirun/${now:%Y-%m-%d_%H-%M-%S}", subdir: "${tcwm_abspath:${output_dir}}"}
  job: {chdir: false, name: lewm}
