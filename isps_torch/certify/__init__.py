"""What the learned controller is certified to do (paper Section 4; ``docs/theory.md``).

* :mod:`~isps_torch.certify.certificate` — the δ-ISpS certificate of Theorem 4.1 (:class:`Certificate`:
  ``k``, ``c̃``, both bounds);
* :mod:`~isps_torch.certify.region` — the certified invariant ball (:class:`CertifiedRegion`,
  :func:`certified_region`; "The certified invariant region"), built from
  :mod:`~isps_torch.certify.coordinates` (``φ``, ``φ^{-1}``, ``ζ*``), :mod:`~isps_torch.certify.set_points`
  (:class:`SetPoint`, the rates ``k_a``, ``W``, ``r_∞``) and :mod:`~isps_torch.certify.boundary` (the distance
  ``r_X`` to ``∂X``);
* :mod:`~isps_torch.certify.tube` — the per-state certified set by tubes (:class:`CertifiedSet`,
  :func:`certify_states`; "Certified set by tubes"), built from :mod:`~isps_torch.certify.tube_radii` (the
  radii ``ρ``, ``p_i``, ``σ_i`` of the tubes) and :mod:`~isps_torch.certify.tube_check` (the per-state check,
  :class:`TubeSettings`, :class:`StateCertificate`), with local model-error bounds from
  :mod:`~isps_torch.certify.local_bounds` (the ball's enclosure, a ladder of boxes) and
  :mod:`~isps_torch.certify.error_map` (:class:`ErrorBoundMap`, bounds per cell of ``X``) read along each tube by
  :mod:`~isps_torch.certify.tube_path`;
* :mod:`~isps_torch.certify.pair_families` — the pair families that sample the region and the certified set
  (``sim.families``: ``region*``, ``certified*``), registered with :data:`isps_torch.sim.pairs.PAIR_SAMPLERS`.
"""

from . import pair_families  # noqa: F401  (registers the region and certified pair families)
from .certificate import Certificate, compute_certificate, decay_rates, practical_constant
from .error_map import ErrorBoundMap
from .coordinates import ball_points, phi_inverse, phi_jacobian, zeta_equilibrium
from .region import CertifiedRegion, RegionSettings, certified_region
from .set_points import RegionError, SetPoint, input_for_set_point, region_rates, set_point
from .tube import CertifiedSet, certified_set, certify_states
from .tube_check import REASONS, CertifiedSetError, StateCertificate, TubeSettings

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
    "ErrorBoundMap",
    "StateCertificate",
    "TubeSettings",
    "certified_set",
    "certify_states",
]
