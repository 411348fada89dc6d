# @package _global_
# TD-MPC2 (Hansen, Su, Wang 2024): config.yaml's values are its own, model= picks the size.
method:
  name: tdmpc2
  eval_every_env_steps: null   # train.eval_every=auto: min(5000, steps // 4) agent steps
