# python scripts/remote_eval.py host=127.0.0.1 port=8765 env=PickCube episodes=100 seed=1000000 output=results.json
# the episodes of rollout_eval.py on the same seeds, the policy behind scripts/serve.py (docs/serving.md)
defaults:
  - env: PickCube
  - _self_

host: 127.0.0.1
port: 8765
token: ${oc.env:CRL_SERVE_TOKEN,null}  # the server's shared secret, where it asks for one
episodes: 100
seed: 1000000
full_episodes: true     # ManiSkill's protocol: run to the limit, report success once and at the end (as rollout_eval.py)
output: results.json

hydra:
  run:
    dir: outputs/remote_eval/${now:%Y-%m-%d_%H-%M-%S}
