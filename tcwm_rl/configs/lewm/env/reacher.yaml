# @package _global_
# dm_control reacher; the goal is a joint configuration.
env: reacher
