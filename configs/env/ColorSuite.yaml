# The colour suite (crl/envs/color_cubes.py): four coloured cubes per scene (one layout per seed under every task), only the instruction says
# which to pick (PickRedCube, PickGreenCube, PickBlueCube, PickYellowCube) or which to stack on which
# (StackRedOnYellow, StackBlueOnGreen). `python scripts/bc.py env=ColorSuite` trains one policy on all six
# (each task's 150 demos by default; data.num_demos=N: N split evenly over them) and evaluates each, on training phrasings and held-out paraphrases.
# Fields are crl.envs.make_env arguments; null keeps each task's setting (crl/envs/tasks.py).
id: ColorSuite
tasks: null         # some of the suite's tasks, e.g. [PickBlueCube, StackRedOnYellow]; null: all six
num_envs: 1
obs_mode: rgb
image_size: 128  # env_rollout.py's; bc.py and correct.py render model.vision.image_size (configs/bc.yaml)
cameras: null
control_mode: null
max_episode_steps: null
robot_uids: null
camera_views: null
proprio: null
instruction: null
reward_mode: null
ignore_terminations: false
