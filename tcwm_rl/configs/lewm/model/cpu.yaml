# @package _global_
# CPU scale: a small conv encoder at 64 px and a 2-layer AdaLN predictor; a cheap CEM scoring the
# whole predicted path.
model:
  name: cpu
  encoder: conv
  image_size: 64
  latent_dim: 64
  backbone_dim: 128
  conv_channels: 32
  projector_dim: 256
  predictor_depth: 2
  predictor_heads: 4
  predictor_head_dim: 32
  predictor_mlp_dim: 256
  predictor_dim: null         # width between predictor blocks; null: latent_dim (LeWM's layout)
  predictor_projector_dim: null     # null: a Linear head after the predictor
  predictor_input_proj: true        # ours: a Linear from the latent to the width; false: none (LeWM's)
  predictor_pos_std: 0.02           # ours: positions N(0, 0.02^2); LeWM's: 1.0
  predictor_block_norms: false      # true: LeWM's LayerNorm inside attention and MLP
  predictor_dropout: 0.0            # LeWM's: 0.1
  action_embedder: mlp              # ours: Linear, SiLU, Linear; lewm: LeWM's Conv1d-smoothed Embedder
  action_smoothed_dim: 10           # action_embedder=lewm: its smoothing width and MLP scale
  action_mlp_scale: 4
  pixel_normalization: symmetric    # ours: pixels to [-1, 1]; imagenet: LeWM's ImageNet mean / std
  history: 3
batch_size: 32               # windows of history + 1 model steps
planner:
  schedule: cem
  horizon: 5                 # model steps (x frame_skip env steps)
  num_samples: 200
  num_elites: 20
  iterations: 8
  min_std: 0.05
  max_std: 1.0
  num_policy_samples: 0
  warm_start: true
  mean_candidate: false      # ours: every candidate drawn; true: candidate 0 is the current mean (LeWM's CEMSolver)
  unbiased_std: false        # ours: the elites' population std; true: the unbiased one (LeWM's)
  clamp_std: true            # ours: std kept in [min_std, max_std]; false: unclamped (LeWM's)
  clamp_actions: true        # ours: candidates within the env's bounds (mapped into the z-scored space with
                             # dataset.normalize_actions); the reference plans unclamped (model=paper)
  autocast_dtype: null       # bfloat16: plan with bf16 matmuls (faster only on CPUs with bf16 units)
  rollout_threads: 1         # CPU: > 1 rolls the candidates out in that many chunks on parallel
                             # threads, 1 torch thread each (timings: benchmarks/results/lewm_planning.md)
cost:
  every_step: true           # mean goal distance over the predicted path; false: the last step's (LeWM;
                             # the comparison is in docs/lewm.md)
