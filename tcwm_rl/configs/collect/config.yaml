# tcwm-collect (recipes/collect.py): collect an offline dataset folder from a goal env, or
# import one from a stable-worldmodel HDF5 file (import_hdf5=PATH: LeWM's released datasets).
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
workers: 1                   # collection processes (spawned; the same episodes as one process, appended in order)
env_options: {}              # keyword arguments of the env's constructor (tcwm_rl/envs/<env>.py), recorded in the
                             # dataset; a recipe loads it only with the same (LeWM model=paper: its env_model/<env>_paper.yaml)
out: null                    # null: runs/datasets/<env>-<image_size>px-fs<frame_skip>-n<episodes>-s<seed>[-<policy>] (import: runs/datasets/<file name>-<image_size>px-fs<frame_skip>)
progress: true
import_hdf5: null            # PATH of a stable-worldmodel HDF5 file: import it (episodes, episode_steps, policy, seed unused)
hdf5:                        # the import's options (tcwm_rl.data.hdf5_import.import_hdf5)
  resize: false              # true: resize frames of another size to image_size (bilinear, antialiased)
  every_phase: true          # one episode per block phase: windows start at every env step, as the reference's clips; false: blocks aligned to episode starts only
  min_episode_steps: 1       # drop (phase) episodes with fewer model steps (LeWM's recipe needs history + 1 and goal_offset / frame_skip + 1)
  columns: null              # observation columns besides pixels and action; null: proprio and state where the file has them

hydra:
  output_subdir: null
  run: {dir: .}
  sweep: {dir: ., subdir: .}
  job: {chdir: false, name: collect}
