"""The backstepping controller of Theorem 4.1, its Lipschitz constants and its gain conditions (SPEC §7–8).

* :class:`BacksteppingController` — ``psi_i``, ``zeta = phi(x)`` and ``u`` for any ``h, n``.
* :func:`estimate_psi_lipschitz` — ``L_{psi_j xi_k} >= sup_X ||d psi_j / d xi_k||_2`` (:class:`PsiLipschitz`).
* :func:`check_gain_conditions` — the theorem's strict gain conditions (:class:`GainCheck`).
* :func:`auto_gains` — gains chosen stage by stage, each a margin above its condition (:class:`AutoGains`).
"""

from .backstepping import BacksteppingController
from .gains import AutoGains, GainCheck, GainCondition, auto_gains, check_gain_conditions, stage_threshold
from .lipschitz import PsiLipschitz, estimate_psi_lipschitz, psi_jacobians

__all__ = [
    "BacksteppingController",
    "PsiLipschitz",
    "estimate_psi_lipschitz",
    "psi_jacobians",
    "GainCondition",
    "GainCheck",
    "check_gain_conditions",
    "stage_threshold",
    "AutoGains",
    "auto_gains",
]
