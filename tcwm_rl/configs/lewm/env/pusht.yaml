# @package _global_
# PushT (gym-pusht). Success: block within 20 px and pi/9 of the goal pose (DINO-WM, LeWM).
env: pusht
