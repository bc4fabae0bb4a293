# A user system from a factory file (path relative to this config, or to the working directory).
name: user_pendulum
seed: 0
system:
  factory: "../examples/user_system.py:make_system"
  kwargs: {coupling: 1.0, damping: 0.2}
data: {source: uniform, samples: 150, noise_std: 0.01}
model: gp
gp: {restarts: 2}
controller: {gains: auto}
bounds: {samples: 50000, target_probability: 0.98}
sim:
  dt: 1.0e-2
  t_final: 10.0
  v_hat: [0.5]
  initial_states:
    - [[1.5, -1.0], [-1.5, 1.0]]
  pairs: 200
output: {dir: runs}
