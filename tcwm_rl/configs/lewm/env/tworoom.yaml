# @package _global_
# TwoRoom: the built-in 2-D navigation task (a point agent, two rooms joined by a door), rendered
# with numpy; the fast embedded default. Success: the agent within 16 / 224 of the frame of the goal
# (stable-worldmodel's 16 px of 224; its arena and frames are another: docs/lewm.md, Env parity).
env: tworoom
