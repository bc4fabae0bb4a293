# Magnetic levitation with the paper's settings (the paper, Section 5): the paper's kernel for f_3, its gains
# lambda_1 = 6.5, lambda_2 = 9.71 (lambda_3, which the paper does not give, from the theorem's condition),
# and its preset error bound ||eta|| ||rho_bar|| = 0.00188.
# Expect the paper's two trajectories to drive xi_3 below 0 within a few steps (a magnet cannot push):
# the backstepping design ignores xi_3 >= 0. The run reports this as trajectory statuses, with the step.
name: maglev_paper
seed: 0
system:
  kind: maglev
  params: {mass: 1.0, gravity: 9.81, resistance: 1.0, alpha: 0.5}
data:
  source: uniform
  samples: 200
  noise_std: 0.01
model: gp
gp:
  hyperparameters:
    # the paper's values for f_3; it gives none for f_2 (= -M g), which is fitted
    3: {signal_std: [119.0], lengthscales: [[6.0, 1.45e4, 14.3]], noise_std: [0.01]}
  restarts: 3
controller:
  gains: [6.5, 9.71, null]
  margin: 0.5
bounds:
  samples: 1000000
  confidence: 0.9999999999
  error_bound: 0.00188
  deterministic: {samples: 2000}
sim:
  dt: 1.0e-3
  t_final: 2.0
  v_hat: [200.0]
  initial_states:
    - [[1.5, 0.5, 7.0], [2.5, -0.5, 2.0]]
  pairs: 200
  save_every: 10
output:
  dir: runs
