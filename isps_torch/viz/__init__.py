"""Figures (matplotlib, PNG) and TensorBoard logging of trajectories, closeness and the δ-ISpS bounds."""

from .figures import (
    closeness_ratio,
    max_ratio_per_pair,
    plot_closeness,
    plot_envelope,
    plot_states,
    plot_violations,
)
from .tensorboard import TensorBoardLogger, decimation_indices

__all__ = [
    "plot_states",
    "plot_closeness",
    "plot_envelope",
    "plot_violations",
    "closeness_ratio",
    "max_ratio_per_pair",
    "TensorBoardLogger",
    "decimation_indices",
]
