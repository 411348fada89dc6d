# tcwm-collect (recipes/collect.py): collect an offline dataset folder from a goal env.
defaults:
  - _self_
  - override hydra/job_logging: stdout   # the dataset folder holds only the dataset: no hydra record, no log file
env: tworoom
episodes: 400
episode_steps: 20            # model steps per episode (x frame_skip env steps)
frame_skip: 5
image_size: 64
policy: null                 # null: the env's default collection policy
seed: 0
out: null                    # null: runs/datasets/<env>-<image_size>px-fs<frame_skip>-n<episodes>-s<seed>[-<policy>]
progress: true

hydra:
  output_subdir: null
  run: {dir: .}
  sweep: {dir: ., subdir: .}
  job: {chdir: false, name: collect}
