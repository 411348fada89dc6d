# @package _global_
# TC-WM's configuration: frozen DINOv2 ViT-S/14 patch features at 224 px, projected latent
# 256 with a 64-d aligned slice, 6-layer predictor, history 3; CEM 300 / 30 / 30. GPU scale.
frozen:
  backend: dinov2_vits14
  output: grid
  input_size: 224
  weights_path: null           # set to dinov2_vits14_pretrain.pth
  feature_stride: null         # dinov2_vits14: 14 (its patch size)
model:
  name: paper
  image_size: 224
  latent_dim: 256
  aligned_dim: 64
  proprio_embed_dim: 64
  projection: linear
  predictor_depth: 6
  predictor_heads: 16
  predictor_head_dim: 64
  predictor_mlp_dim: 2048
  proprio_head_dim: 256
  history: 3
batch_size: 128
optim:
  lr: 5.0e-5
  weight_decay: 1.0e-3
train:
  steps: 20000
planner:
  schedule: cem
  horizon: 5
  num_samples: 300
  num_elites: 30
  iterations: 30
  min_std: 0.05
  max_std: 1.0
  num_policy_samples: 0
  warm_start: true
  autocast_dtype: null
  rollout_threads: 1         # CPU: > 1 rolls the candidates out in that many chunks on parallel
                             # threads, 1 torch thread each (benchmarks/results/lewm_planning.md)
eval:                        # LeWM's reference protocol, as LeWM's model=paper (docs/lewm.md); TC-WM trains on raw
  task_source: dataset       # actions (no dataset.normalize_actions)
  seed: 42
  receding_horizon: 5
  history: 1
