# python scripts/export_dataset.py cache=data/<cache> out=DIR [fps=N]   (the format and mapping: docs/datasets.md)
cache: ???               # a crl demo cache directory (data/<task>-<n>demos-<px>px-s<stride>-<hash>, with meta.json)
out: ???                 # the LeRobot dataset directory to write (new, or empty)
fps: null                # null: the frames' real rate, ManiSkill's 20 Hz control over the cache's frame stride (5 at 4);
                         # a number relabels the timestamps (frame_index / fps)
robot_type: null         # info.json's robot_type; null: the cache's robot (panda)

hydra:
  output_subdir: null
  run:
    dir: outputs/export_dataset/${now:%Y-%m-%d_%H-%M-%S}
