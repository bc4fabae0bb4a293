# Two-link manipulator with the paper's settings (the paper, Section 5): its kernels, gains lambda = (1, 2.5) and preset
# error bound 0.19 with a 25^4 Monte Carlo grid. The gains sit exactly on the theorem's boundary
# (lambda_2 = 1.5 + L with L = 1), so k = 0: the run reports the failed check and no certificate.
name: manipulator_paper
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
  hyperparameters:
    2:
      signal_std: [178.0, 287.0]
      lengthscales: [[2.11, 0.516, 190.0, 356.0], [2.28, 0.494, 142.0, 458.0]]
      noise_std: [0.01, 0.01]
controller:
  gains: [1.0, 2.5]
bounds:
  samples: 390625   # 25^4
  grid: true
  confidence: 0.9999999999
  error_bound: 0.19
sim:
  dt: 1.0e-2
  t_final: 20.0
  v_hat: [-1.0, 2.0]
  initial_states:
    - [[3.0, -2.65, 0.1, 0.1], [-3.0, 1.65, -0.1, -0.1]]
  pairs: 200
  save_every: 10
output:
  dir: runs
