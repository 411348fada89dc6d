# recipes/collect.py: collect an offline dataset folder from a goal env.
env: tworoom
episodes: 400
episode_steps: 20            # model steps per episode (x frame_skip env steps)
frame_skip: 5
image_size: 64
policy: null                 # null: the env's default collection policy
seed: 0
out: null                    # null: runs/datasets/<env>-<image_size>px-fs<frame_skip>-n<episodes>-s<seed>[-<policy>]
progress: true
