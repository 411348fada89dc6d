# @package _global_
# CPU scale: frozen EfficientNet-Lite0 (ImageNet weights from its PyPI package) at 96 px,
# pooled 1280-d; latent 64 (16 aligned); 2-layer predictor; a cheap CEM.
frozen:
  backend: efficientnet_lite0  # efficientnet_lite0 | dinov2_vits14 | lewm
  output: pooled               # pooled | grid (the last feature map as patches)
  input_size: 96
  weights_path: null           # dinov2_vits14: the .pth file; lewm: a LeWM run's folder
  feature_stride: null         # efficientnet_lite0: 32 (null: the last map) | 16 | 8
model:
  name: cpu
  image_size: 64               # dataset frames; the frozen encoder resizes to frozen.input_size
  latent_dim: 64
  aligned_dim: 16
  proprio_embed_dim: 32
  projection: linear           # linear (TC-WM) | random | mlp (ablations)
  predictor_depth: 2
  predictor_heads: 4
  predictor_head_dim: 32
  predictor_mlp_dim: 256
  proprio_head_dim: 128
  history: 3
batch_size: 64
planner:
  schedule: cem
  horizon: 5
  num_samples: 200
  num_elites: 20
  iterations: 8
  min_std: 0.05
  max_std: 1.0
  num_policy_samples: 0
  warm_start: true
  autocast_dtype: null
  rollout_threads: 1         # CPU: > 1 rolls the candidates out in that many chunks on parallel
                             # threads, 1 torch thread each (benchmarks/results/lewm_planning.md)
