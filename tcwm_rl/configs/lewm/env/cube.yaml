# @package _global_
# ogbench visual-cube-single; renders ~5 steps/s on CPU: GPU scale. Success: the cube within 0.04 m of
# the goal's (OGBench's rule, which stable-worldmodel keeps).
env: cube
