# TD3 on the softfinger environments, rl-zoo3's format (see sac.yml for the commands and
# the measurements behind gamma and the nominal finger; TD3 is not tuned beyond them).
SoftFingerReach-v0:
  n_timesteps: 100000
  policy: MultiInputPolicy
  gamma: 0.9
  learning_starts: 1000
  batch_size: 256
  buffer_size: 300000
  noise_type: normal
  noise_std: 0.1
  policy_kwargs: "dict(net_arch=[256, 256])"
  env_kwargs:
    obs_mode: perception
    randomize: false

SoftFingerTrack-v0:
  n_timesteps: 200000
  policy: MultiInputPolicy
  gamma: 0.95
  learning_starts: 2000
  batch_size: 256
  buffer_size: 300000
  noise_type: normal
  noise_std: 0.1
  policy_kwargs: "dict(net_arch=[256, 256])"
  env_kwargs:
    obs_mode: perception
