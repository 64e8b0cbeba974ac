# @package _global_
# A body of your own: python recipes/intersad_t.py body=path/to/robot.xml (any MJCF file MuJoCo compiles;
# every actuator needs a ctrlrange). That is short for body=mjcf env.body=path/to/robot.xml body.name=robot.
# Observation: every joint position and velocity, then env.body's named sensors if it is written as
# {path: FILE, sensors: [NAME, ...], reward_sensor: NAME}; the body's default control step is its
# physics step (set env.control_timestep). Sizes: the cheetah's (Table I), a starting point.
body:
  name: ???
env:
  body: ???
  defect: ???        # your body has no shipped defect: name the one its test fleets carry (a list of edits)
  obs_noise: 0.02
model:
  hidden: 32
  embed_dim: 16
train:
  iterations: 2000
  warmup: 500
