"""isps_torch — learning-based incremental stabilization (δ-ISpS) of strict-feedback systems.

The data path follows the paper: system → data → GP → bounds → controller → certificate → simulation → report.
This module is the one place a user imports from.

Examples:
    >>> import isps_torch as ip
    >>> plant = ip.maglev_system()
    >>> ctrl = ip.BacksteppingController(plant, list(plant.drifts), [1.5, 3.0, 12.0])  # exact-model controller
    >>> ctrl.transform(plant.center().unsqueeze(0)).shape
    torch.Size([1, 3])
"""

from .bounds import (
    clopper_pearson,
    deterministic_eta,
    greedy_information_gain,
    max_posterior_std,
    monte_carlo_inverse,
    monte_carlo_probability,
    rkhs_eta,
)
from .certify.certificate import Certificate, compute_certificate
from .certify.region import (
    CertifiedRegion,
    RegionError,
    SetPoint,
    certified_region,
    input_for_set_point,
    phi_inverse,
    set_point,
)
from .certify.tube import (
    CertifiedSet,
    CertifiedSetError,
    StateCertificate,
    TubeSettings,
    certified_set,
    certify_states,
)
from .control import BacksteppingController, auto_gains, check_gain_conditions, estimate_psi_lipschitz
from .data.dataset import DriftDataset, SubsystemData, build_dataset
from .data.design import Design, DesignSettings, greedy_variance_design, grid_design, sobol_design
from .data.sources import collect_data
from .experiment.config import ConfigError, ExperimentConfig, load_config
from .experiment.load import LoadedRun, load_run, simulate_run
from .experiment.run_folder import RunFolder, inspect_run
from .experiment.runner import RunResult, run_experiment
from .experiment.stages.system import config_set_point
from .experiment.sweep import SweepError, SweepResult, plan_sweep, run_sweep
from .gp import DriftGP, ExactPosterior, GPHyperparameters, ModelFittingError, fit_gp
from .gp.multitask import (
    MultitaskDriftGP,
    MultitaskHyperparameters,
    MultitaskPosterior,
    fit_drift_gp,
    fit_multitask_gp,
    load_drift_gp,
)
from .sim import RK4, RK4Solution, TimeGridError, odeint_rk4, sample_pairs, simulate_pairs
from .sim.status import TrajectoryStatus
from .systems import StrictFeedbackSystem, build_from_factory, maglev_system, manipulator_system
from .viz import TensorBoardLogger

__all__ = [
    # systems and data
    "StrictFeedbackSystem",
    "maglev_system",
    "manipulator_system",
    "build_from_factory",
    "collect_data",
    "build_dataset",
    "DriftDataset",
    "SubsystemData",
    # data design (Theory: data design)
    "greedy_variance_design",
    "grid_design",
    "sobol_design",
    "Design",
    "DesignSettings",
    # GP
    "fit_gp",
    "DriftGP",
    "ExactPosterior",
    "GPHyperparameters",
    "ModelFittingError",
    "fit_multitask_gp",
    "fit_drift_gp",
    "load_drift_gp",
    "MultitaskDriftGP",
    "MultitaskHyperparameters",
    "MultitaskPosterior",
    # bounds
    "max_posterior_std",
    "clopper_pearson",
    "monte_carlo_probability",
    "monte_carlo_inverse",
    "greedy_information_gain",
    "rkhs_eta",
    "deterministic_eta",
    # controller and certificate
    "BacksteppingController",
    "estimate_psi_lipschitz",
    "check_gain_conditions",
    "auto_gains",
    "Certificate",
    "compute_certificate",
    # certified invariant region (Theory: certified region)
    "CertifiedRegion",
    "RegionError",
    "certified_region",
    "phi_inverse",
    "set_point",
    "input_for_set_point",
    "config_set_point",
    "SetPoint",
    # certified set by tubes: each initial state certified by a tube around its linear nominal
    "CertifiedSet",
    "CertifiedSetError",
    "StateCertificate",
    "TubeSettings",
    "certified_set",
    "certify_states",
    # simulation
    "RK4",
    "RK4Solution",
    "TimeGridError",
    "odeint_rk4",
    "simulate_pairs",
    "sample_pairs",
    "TrajectoryStatus",
    # experiments
    "ExperimentConfig",
    "ConfigError",
    "load_config",
    "run_experiment",
    "RunResult",
    "load_run",
    "simulate_run",
    "LoadedRun",
    "run_sweep",
    "plan_sweep",
    "SweepResult",
    "SweepError",
    "RunFolder",
    "inspect_run",
    "TensorBoardLogger",
]

__version__ = "0.1.0"
