# python scripts/env_rollout.py env=PickCube [episodes=2] [seed=0]
defaults:
  - env: PickCube
  - _self_

episodes: 2
seed: 0
output: null  # a JSON file for the figures, if set

hydra:
  run:
    dir: outputs/env_rollout/${now:%Y-%m-%d_%H-%M-%S}
