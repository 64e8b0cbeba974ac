# @package _global_
# A cheetah fleet whose anomalous robots have a miscalibrated reward sensor (reported reward x scale);
# their dynamics are normal. Test fleets as in InterSAD-T: 1000 robots, 10% anomalous.
env:
  name: cheetah_reward
  kind: fleet
  body: cheetah
  reward_anomaly: scale   # scale (RewardScale) | bias (RewardBias) (components/registry.py), or {_target_: ...}
  obs_noise: 0.02
  horizon: 10
  search: true            # InterSAD-R (search), an open-loop probe: robots of one body answer it alike
  explore_std: 0.1
  anomaly_name: reward_scale
  anomaly_strengths: [1.1, 1.2, 1.5]
test:
  num_systems: 1000
  anomaly_ratio: 0.1
