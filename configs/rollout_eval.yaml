# python scripts/rollout_eval.py [checkpoint=DIR] env=PickCube episodes=100 seed=1000000 output=results.json
defaults:
  - env: PickCube
  - _self_

checkpoint: null        # a policy directory (save_pretrained) or a run directory (its last policy); null: the newest under runs/
runs_dir: runs
episodes: 100
seed: 1000000
replan_interval: null   # steps of each chunk executed before re-planning; null: the checkpoint's (its run's), else the task's (most: the whole chunk)
full_episodes: true     # ManiSkill's protocol: run to the limit, report success once and at the end
output: results.json
videos: 2               # episodes saved as captioned videos: the human-view camera beside the policy's view
video_format: mp4       # or gif
attention_steps: [0, 30, 60]   # frames of the first episode with STC/SRC maps overlaid
contrast_instruction: null     # a second instruction for the side-by-side maps; null: another task's
instructions: train     # train: the phrasings trained on; heldout: the task's paraphrases never trained on

hydra:
  run:
    dir: outputs/rollout_eval/${now:%Y-%m-%d_%H-%M-%S}
