# The env defaults (vfe_env.EnvConfig) spelt out: one 6 x 6 m room, 5 objects, Habitat ObjectNav's
# conventions (STOP action, success within 1 m, 0.25 m forward / 30 degree turns, 500 steps).
#   python -c "import vfe_env; print(vfe_env.load_task('default'))"
#   gym.make("VFEObjectSearch-v0", **vfe_env.load_task("default"))
# tests/test_tasks.py checks that every value here is the EnvConfig default.
room_size: [6.0, 6.0]
layout: open
n_objects: 5
max_steps: 500
success_distance: 1.0
robot:
  forward_step: 0.25
  turn_angle: 30.0
