# @package _global_
# LeWM's released configuration: ViT-tiny (patch 14, 224 px, CLS 192) + BatchNorm projector,
# 6-layer AdaLN-zero predictor (16 heads x 64, MLP 2048), history 3; CEM 300 / 30 / 30,
# horizon 5; AdamW lr 5e-5, batch 128. GPU scale.
model:
  name: paper
  encoder: vit
  image_size: 224
  latent_dim: 192
  backbone_dim: 192
  vit_patch: 14
  vit_depth: 12
  vit_heads: 3
  vit_eps: 1.0e-12            # LeWM's encoder is HuggingFace's ViTModel (LayerNorm eps 1e-12, its init)
  vit_init: hf
  pixel_normalization: imagenet   # LeWM's ToImage: x / 255, then ImageNet mean / std
  projector_dim: 2048
  predictor_depth: 6
  predictor_heads: 16
  predictor_head_dim: 64
  predictor_mlp_dim: 2048
  predictor_dim: null         # width between predictor blocks; null: latent_dim (LeWM's layout)
  predictor_projector_dim: 2048     # LeWM's pred_proj: Linear-BatchNorm-GELU-Linear through 2048
  predictor_input_proj: false       # LeWM's predictor layout (module.Predictor; weights load with
  predictor_pos_std: 1.0            # tcwm_rl.convert.from_lewm): no input Linear, positions N(0, 1),
  predictor_block_norms: true       # a LayerNorm inside attention and MLP, dropout 0.1,
  predictor_dropout: 0.1            # its Conv1d-smoothed action Embedder (smoothed 10, MLP x4)
  action_embedder: lewm
  action_smoothed_dim: 10
  action_mlp_scale: 4
  history: 3
batch_size: 128
optim:                       # LeWM's scripts/train/config/lewm.yaml: AdamW lr 5e-5, weight decay 1e-3
  lr: 5.0e-5
  weight_decay: 1.0e-3
train:                       # LeWM's trainer: 100 epochs, bf16, clip 1.0; warm-up 1% then cosine to 0
  steps: null
  epochs: 100
  lr_schedule: warmup_cosine
  warmup_steps: 0
  warmup_fraction: 0.01
  schedule_interval: step    # what its code does (its config's `interval: epoch` is never read: docs/lewm.md)
  precision: bf16
  grad_clip: 1.0
loss:
  sigreg_weight: 0.09        # LeWM's loss.sigreg.weight (1024 projections, 17 knots: config.yaml)
planner:
  schedule: cem
  horizon: 5
  num_samples: 300
  num_elites: 30
  iterations: 30
  min_std: 0.05
  max_std: 1.0               # the initial std (stable-worldmodel's CEMSolver var_scale 1)
  num_policy_samples: 0
  warm_start: true
  mean_candidate: true       # as CEMSolver: candidate 0 is the current mean,
  unbiased_std: true         # the elites' unbiased std, unclamped
  clamp_std: false           # (tests/planners/test_cem_reference_parity.py)
  clamp_actions: false       # z-scored actions, unclamped (the reference's CEMSolver)
  autocast_dtype: null       # bfloat16: plan with bf16 matmuls (faster only on CPUs with bf16 units)
  rollout_threads: 1         # CPU: > 1 rolls the candidates out in that many chunks on parallel
                             # threads, 1 torch thread each (benchmarks/results/lewm_planning.md)
cost:
  every_step: false          # LeWM: squared distance of the last predicted latent to the goal's
dataset:
  normalize_actions: true    # stable-worldmodel's column_normalizer: actions z-scored with the dataset's statistics
eval:                        # the reference's protocol (scripts/plan/config/*.yaml, eval_wm.py, policy.py)
  task_source: dataset       # random rows of the dataset file
  seed: 42
  receding_horizon: 5        # plan_config: horizon 5, receding_horizon 5: 2 solves per 50-step episode
  history: 1                 # PlanConfig.history_len (its default): plans from the current frame only
