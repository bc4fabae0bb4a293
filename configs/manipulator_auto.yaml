# Two-link manipulator with fitted GP hyperparameters, automatic gains and the Monte Carlo inverse bound.
name: manipulator_auto
seed: 0
system:
  kind: manipulator
  params: {mass: 1.0, length: 1.0, gravity: 9.81}
data:
  source: uniform
  samples: 400
  noise_std: 0.01
model: gp
gp:
  restarts: 3
  max_iter: 200
controller:
  gains: auto
  margin: 0.5
bounds:
  samples: 200000
  confidence: 0.9999999999
  target_probability: 0.98
sim:
  dt: 1.0e-2
  t_final: 20.0
  v_hat: [-1.0, 2.0]
  initial_states:
    - [[3.0, -2.65, 0.1, 0.1], [-3.0, 1.65, -0.1, -0.1]]
  pairs: 1000
  save_every: 10
output:
  dir: runs
