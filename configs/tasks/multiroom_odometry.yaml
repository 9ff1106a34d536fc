# Four rooms in a 10 x 8 m footprint (2 x 2, interior walls with a 1 m doorway between every two
# neighbouring rooms, door positions drawn per episode), 10 objects of which 2 are of the target's
# near class when it has one (desk for a table, dresser for a night stand and back), and a start
# pose that sees no target object from any heading (it is behind walls). Habitat's ObjectNav
# conventions: STOP, success within 1 m, 0.25 m forward / 30 degree turns, 500 steps.
# The depth observation is included: agents/frontier.py builds its occupancy map from it.
# multiroom_odometry: the same task, with the SLAM's odometry model set to the robot's odometry noise
# (RobotConfig.odometry_noise, 0.01 m, 0.01 m, 0.01 rad per step) instead of vfe.slam.EMConfig's default
# (0.05, 0.05, 0.02), which trusts the odometry 5x less than it should and lets landmark associations move
# the pose estimate by up to 3 m (docs/results/agents.md, session 24). Not the multiroom task itself until
# every multiroom row of the README is re-measured under it.
room_size: [10.0, 8.0]
layout: grid
room_grid: [2, 2]
door_width: 1.0
wall_thickness: 0.1
n_objects: 10
placement: all
near_distractors: 2
target_hidden: true
max_steps: 500
success_distance: 1.0
include_depth: true
robot:
  forward_step: 0.25
  turn_angle: 30.0
mapper:
  odometry_sigma: [0.01, 0.01, 0.01]
