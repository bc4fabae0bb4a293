"""What the learned controller is certified to do (paper Section 4; ``docs/theory.md``).

* :mod:`~isps_torch.certify.certificate` — the δ-ISpS certificate of Theorem 4.1 (:class:`Certificate`:
  ``k``, ``c̃``, both bounds);
* :mod:`~isps_torch.certify.region` — the certified invariant ball (:class:`CertifiedRegion`,
  :func:`certified_region`; "The certified invariant region");
* :mod:`~isps_torch.certify.tube` — the per-state certified set by tubes (:class:`CertifiedSet`,
  :func:`certify_states`; "Certified set by tubes").
"""

from .certificate import Certificate, compute_certificate, decay_rates, practical_constant
from .region import (
    CertifiedRegion,
    RegionError,
    RegionSettings,
    SetPoint,
    ball_points,
    certified_region,
    input_for_set_point,
    phi_inverse,
    phi_jacobian,
    region_rates,
    set_point,
    zeta_equilibrium,
)
from .tube import (
    REASONS,
    CertifiedSet,
    CertifiedSetError,
    StateCertificate,
    TubeSettings,
    certified_set,
    certify_states,
)

__all__ = [
    "Certificate",
    "compute_certificate",
    "decay_rates",
    "practical_constant",
    "CertifiedRegion",
    "RegionError",
    "RegionSettings",
    "SetPoint",
    "ball_points",
    "certified_region",
    "input_for_set_point",
    "phi_inverse",
    "phi_jacobian",
    "region_rates",
    "set_point",
    "zeta_equilibrium",
    "REASONS",
    "CertifiedSet",
    "CertifiedSetError",
    "StateCertificate",
    "TubeSettings",
    "certified_set",
    "certify_states",
]
