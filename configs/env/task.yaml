# The env config of every task and suite: `env=<Name>` is this file with `id: <Name>`, one option per entry of the task registry (crl/envs/tasks.py), registered by crl.envs.configs when crl.envs is
# imported; a task that needs other fields can have its own configs/env/<Name>.yaml, which wins. Fields are
# crl.envs.make_env / ManiSkillEnv arguments; null keeps the task's registered setting (instruction, control mode,
# episode limit, cameras, robot, views, proprio entries).
id: ???             # the task or suite, e.g. PickCube, ColorSuite
tasks: null         # a suite's: some of its tasks, e.g. [PickBlueCube, StackRedOnYellow]; null: all of them
num_envs: 1
obs_mode: rgb
image_size: 128  # env_rollout.py's; bc.py and correct.py render model.vision.image_size (configs/bc.yaml)
cameras: null      # e.g. [base_camera, hole_camera] on PegInsertionSide (TaskSpec.added_cameras)
control_mode: null
max_episode_steps: null
robot_uids: null   # e.g. panda_wristcam with cameras [base_camera, hand_camera]
camera_views: null  # {camera: {fov: radians, eye: [x,y,z], target: [x,y,z]}}; null: the task's (crl/envs/tasks.py)
proprio: null       # state entries read, e.g. [qpos, tcp_pose, goal_pos]; null: the task's (crl/envs/tasks.py)
instruction: null
reward_mode: null
ignore_terminations: false
