# PPO on the softfinger environments, rl-zoo3's format (see sac.yml for the commands;
# a starting point, not tuned: only SAC's choices are measured).
# 8 environments: on-policy rollouts are where a vector env pays (one batched CNN
# forward per step for all eight with `softfinger train-agent`).
SoftFingerReach-v0:
  n_timesteps: 500000
  policy: MultiInputPolicy
  n_envs: 8
  n_steps: 256
  batch_size: 256
  gamma: 0.95
  gae_lambda: 0.9
  n_epochs: 10
  learning_rate: 0.0003
  policy_kwargs: "dict(net_arch=[128, 128], log_std_init=-1.0)"
  env_kwargs:
    obs_mode: perception
    randomize: false

SoftFingerTrack-v0:
  n_timesteps: 1000000
  policy: MultiInputPolicy
  n_envs: 8
  n_steps: 512
  batch_size: 256
  gamma: 0.95
  gae_lambda: 0.9
  n_epochs: 10
  learning_rate: 0.0003
  policy_kwargs: "dict(net_arch=[128, 128], log_std_init=-1.0)"
  env_kwargs:
    obs_mode: perception
