"""Simulation: the batched RK4 integrator, closed-loop pairs, trajectory statuses."""

from .rk4 import RK4, RK4Solution, TimeGridError, num_steps, odeint_rk4, rk4_step, save_indices

__all__ = ["RK4", "RK4Solution", "TimeGridError", "num_steps", "odeint_rk4", "rk4_step", "save_indices"]
