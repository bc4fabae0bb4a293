# Two-link manipulator with designed data (docs/theory.md, data design): the paper's kernels and box, 400 greedy maximum-variance
# inputs (the kernels are fixed, so the design needs no targets), automatic gains and the error bound from the
# Monte Carlo inverse at probability 0.98 on the paper's 25^4 grid. Against manipulator_paper.yaml (uniform
# inputs), ||rho_bar|| drops from ~3 to ~0.04 and the error bound from ~0.28 to ~0.045, which is what makes
# the paper's box hold a certified invariant region (docs/theory.md, certified region).
name: manipulator_design
seed: 0
system:
  kind: manipulator
  params: {mass: 1.0, length: 1.0, gravity: 9.81}
data:
  source: greedy_variance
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
  gains: auto
  margin: 0.5
bounds:
  samples: 390625   # 25^4
  grid: true
  confidence: 0.9999999999
  target_probability: 0.98
sim:
  dt: 1.0e-2
  t_final: 20.0
  v_hat: [-1.0, 2.0]
  initial_states:
    - [[3.0, -2.65, 0.1, 0.1], [-3.0, 1.65, -0.1, -0.1]]
  pairs: 200
  # add the region families to start pairs inside the certified region (docs/theory.md, certified region; none may leave X):
  # --set "sim.families=[uniform,near,input,region,region_near]" (an error when the data give no region)
  save_every: 10
output:
  dir: runs
