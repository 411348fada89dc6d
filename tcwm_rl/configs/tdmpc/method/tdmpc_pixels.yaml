# @package _global_
# TD-MPC from pixels: method=tdmpc with the reference's modality=pixels (nicklashansen/tdmpc
# f4d85ec cfgs/pixels.yaml over cfgs/default.yaml; a domain's cfgs/tasks/*.yaml still wins, so
# dog keeps batch_size 2048). TOLD's pixel encoder (models/told.py: told_encoder for [C, H, W],
# helper.py: enc) at model=told's num_channels 32 and RandomShiftsAug pad 4 = int(84 / 21).
defaults:
  - tdmpc
  - _self_
obs: pixels
image_size: 84                 # img_size; another size keeps shift_pad 4 (reference: size // 21)
frame_stack: 3
steps: ${tdmpc_steps:3000000}  # train_steps: 3000000/${action_repeat} (tasks/dog.yaml: 5M)
batch_size: ${tdmpc_task:batch_size,256}  # tasks/dog.yaml: 2048
optim:
  lr: ${tdmpc_task:lr,3.0e-4}       # tasks/dog.yaml: 3e-4 too
