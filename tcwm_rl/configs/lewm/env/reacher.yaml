# @package _global_
# dm_control reacher; the goal is a joint configuration. Success: both joints within 0.05 rad of the
# goal's (stable-worldmodel's qpos_match task).
env: reacher
