# @package _global_
# TwoRoom: the built-in 2-D navigation task (a point agent, two rooms joined by a door), rendered
# with numpy; the fast embedded default. Success: the agent within the env's radius of the goal.
env: tworoom
