# The shrunken task of configs/ppo/*.yaml (the shipped policies' env): a 3.5 x 3.5 m room with
# 3 objects and 100 steps. tests/test_tasks.py checks it matches configs/ppo/default.yaml's env section.
room_size: [3.5, 3.5]
layout: open
n_objects: 3
max_steps: 100
success_distance: 1.0
robot:
  forward_step: 0.25
  turn_angle: 30.0
