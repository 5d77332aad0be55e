# ManiSkill task PegInsertionSide on the CPU simulator. Fields are crl.envs.make_env / ManiSkillEnv arguments;
# null keeps the task's registered setting (crl/envs/tasks.py: instruction, control mode,
# episode limit, cameras, robot).
id: PegInsertionSide
num_envs: 1
obs_mode: rgb
image_size: 128  # env_rollout.py's; bc.py and correct.py render model.vision.image_size (configs/bc.yaml)
cameras: null      # null: [base_camera]. [base_camera, hole_camera] adds a static camera aimed at the box's hole
                   # (crl/envs/tasks.py PEG_HOLE_VIEW, TaskSpec.added_cameras)
                   # measured in session 38: 2% / grasped 32% / pre-inserted 4% at 128 px, 4,000 steps (the wrist's 2 / 38 / 5%)
control_mode: null
max_episode_steps: null
robot_uids: null   # null: panda (front view only). panda_wristcam + cameras [base_camera, hand_camera] measured in session 36:
                   # 2% / grasped 38% at 128 px, 4,000 steps (front only, 6,000: 0 / 70%); its hand camera never sees the hole
camera_views: null  # {camera: {fov: radians, eye: [x,y,z], target: [x,y,z]}}; null: the task's (crl/envs/tasks.py)
proprio: null       # state entries read, e.g. [qpos, tcp_pose, goal_pos]; null: the task's (crl/envs/tasks.py)
instruction: null
reward_mode: null
ignore_terminations: false
