# @package _global_
# PushT (gym-pusht). Success: stable-worldmodel's eval_state (LeWM, DINO-WM): agent and block positions
# within 20 px jointly and the block angle within pi/9 of the goal state's.
env: pusht
