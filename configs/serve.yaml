# python scripts/serve.py checkpoint=DIR [host=127.0.0.1] [port=8765]   (protocol and security: docs/serving.md)
# CRL_SERVE_TOKEN=<secret> python scripts/serve.py checkpoint=DIR      # every client must present the secret
checkpoint: ???          # a policy directory (save_pretrained) or a run directory (its last policy)
host: 127.0.0.1          # loopback only; 0.0.0.0 lets every machine that reaches this one in: set a token then
port: 8765               # 0: a free port (the line "listening on ws://HOST:PORT" says which)
token: ${oc.env:CRL_SERVE_TOKEN,null}  # shared secret; from the environment, so it stays out of ps and shell history
task: null               # what the policy was trained on (its instructions, the re-plan default); null: the run's results.json where there is one
replan_interval: null    # steps of each chunk executed before re-planning; null: the checkpoint's, else the task's, else the whole chunk (as rollout_eval.py)
max_message_bytes: null  # larger requests are answered with an error; null: twice one request of this policy + 64 KiB
threads: null            # torch intra-op threads for the policy; null: torch's default (one per core)

hydra:
  output_subdir: null    # no copy of the config (nor of a token= override) beside the log
  run:
    dir: outputs/serve/${now:%Y-%m-%d_%H-%M-%S}
