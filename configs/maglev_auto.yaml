# Magnetic levitation with fitted GP hyperparameters, automatic gains and the error bound from the
# Monte Carlo inverse at a target probability (so that c_tilde reflects the model's real error).
# The quick start's main job.
name: maglev_auto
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
  pairs: 250   # over the nine families (a 256-row GEMM tile pair per step: the quick start stays near 3 minutes)
  # region*: pairs in the certified ball region R, which provably stays in X; certified*: pairs whose two
  # states are certified by their tubes (the certified set, certify section), which provably stay in X too
  families: [uniform, near, input, region, region_near, region_input, certified, certified_near, certified_input]
  save_every: 20
certify:
  states: 20000          # uniform states of X certified by their tubes
  reference_states: 2000 # the first of them simulated with the true plant: the empirical stay-set
output:
  dir: runs
