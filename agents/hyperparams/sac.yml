# SAC on the softfinger environments, in rl-zoo3's format (one entry per env id):
#   python -m rl_zoo3.train --gym-packages softfinger_env --env SoftFingerReach-v0 --algo sac \
#       --conf-file "$(python -c 'import agents.training as t; print(t.hyperparams_file("sac"))')"
#   softfinger train-agent --algo sac --env SoftFingerReach-v0 --out runs/sac   # same entry, plus held-out evals
# The observation is a Dict (target, pressure, markers, ...): MultiInputPolicy flattens
# and concatenates it (rl-zoo3's MlpPolicy fallback refuses a Dict).
# gamma 0.9: Reach rewards the marker error at every step of a 3 s episode, so a
# horizon of ~10 steps (0.33 s, the finger's settling time) is all the credit
# assignment it needs. Measured (benchmarks/results/agent_choices.{png,json}, 20
# held-out seeds): on the perceived observation, nominal finger, 90 % success after
# 6 min (20,000 steps); on the state observation 100 % after 6 min. With domain
# randomisation (payload, stiffness, pushes, light) no choice tried (gamma 0.9 / 0.99,
# 64 / 256 units, absolute or relative actions, the marker error as a feature) passed
# 10 % in 10 min, so the entry trains on the nominal finger: add
# `--env-kwarg randomize=true` to train under randomisation.
SoftFingerReach-v0:
  n_timesteps: 60000
  policy: MultiInputPolicy
  gamma: 0.9
  learning_starts: 1000
  batch_size: 256
  buffer_size: 300000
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
  policy_kwargs: "dict(net_arch=[256, 256])"
  env_kwargs:
    obs_mode: perception
