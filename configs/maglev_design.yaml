# Magnetic levitation as maglev_auto.yaml (fitted hyperparameters, automatic gains, the Monte Carlo inverse),
# with designed data (docs/theory.md, data design): per unknown f_i, a pilot Sobol set of a quarter of the 200 inputs is measured
# and fitted, then the other inputs are chosen by greedy maximum variance in 4 batches, refitting between
# batches (the refits use the gp section's restarts and max_iter).
name: maglev_design
seed: 0
system:
  kind: maglev
  params: {mass: 1.0, gravity: 9.81, resistance: 1.0, alpha: 0.5}
data:
  source: greedy_variance
  samples: 200
  noise_std: 0.01
  design: {batches: 4}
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
  dt: 5.0e-3
  t_final: 20.0
  v_hat: [200.0]
  initial_states:
    - [[1.5, 0.5, 7.0], [2.5, -0.5, 2.0]]
  pairs: 1000
  families: [uniform, near, input]
  save_every: 20
output:
  dir: runs
