# @package _global_
# ogbench visual-cube-single; renders ~5 steps/s on CPU: GPU scale.
env: cube
