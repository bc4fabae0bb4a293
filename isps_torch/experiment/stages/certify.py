"""Stage 5, certify (SPEC §8, Theorem 4.1; §13 the certified region): ``k``, ``c~``, both bounds, and the
region's slot -> ``stages/certify.json``.

The certified invariant region (SPEC §13) is computed in :func:`compute_region`, after the certificate, from
the error bounds, the controller and its Lipschitz table; it returns the region object (``None``: not asked
for, or not computed) that :class:`CertifyResult.region` carries to the simulate stage (its ``region`` pair
family) and the report (its metrics and figures). Its JSON goes into ``stages/certify.json["region"]``
(:func:`region_record`), from which :func:`region_from_record` rebuilds it for ``load_run``.
"""

from __future__ import annotations

from typing import Any

from ...certificate import Certificate, compute_certificate
from ...control.gains import GainCheck
from .common import StageContext
from .results import BoundsResult, CertifyResult, ControlResult


def certify(ctx: StageContext, bounds: BoundsResult, control: ControlResult) -> CertifyResult:
    """The certificate of Theorem 4.1 for the controller's gains and the bounds' ``b_i``, and the region."""
    with ctx.timed("certify"):
        cert = certificate_of(bounds, control)
        ctx.log(certificate_line(cert, control.check))
        region = compute_region(ctx, bounds, control, cert)
    result = CertifyResult(certificate=cert, region=region)
    ctx.write_record("certify", certify_record(result))
    return result


def certificate_of(bounds: BoundsResult, control: ControlResult) -> Certificate:
    """:func:`~isps_torch.certificate.compute_certificate` of the two stages' results (cheap, exact)."""
    return compute_certificate(
        list(control.gains),
        control.lipschitz,
        list(bounds.error_bounds),
        probability=bounds.probability_lower,
        probability_source=bounds.probability_source,
    )


def compute_region(
    ctx: StageContext, bounds: BoundsResult, control: ControlResult, certificate: Certificate
) -> object | None:
    """The certified invariant region (SPEC §13): the hook where the region is computed. ``None`` for now."""
    return None


def region_record(region: object | None) -> Any:
    """The region's JSON for ``stages/certify.json`` (``None`` when there is none)."""
    if region is None:
        return None
    to_dict = getattr(region, "to_dict", None)
    return to_dict() if to_dict is not None else None


def region_from_record(
    ctx: StageContext, bounds: BoundsResult, control: ControlResult, certificate: Certificate, rec: Any
) -> object | None:
    """Rebuild the region from :func:`region_record`'s JSON (``load_run``; ``ctx.cfg`` is the reusing run's
    config, whose ``sim`` may differ from the parent's: recompute here if the region depends on it). ``None``
    for now."""
    return None


def certificate_line(cert: Certificate, check: GainCheck) -> str:
    if not cert.certified:
        return (
            f"certificate: NONE (k = {cert.k:.4g} <= 0); gain conditions "
            f"{'hold' if check.ok else 'fail'}: the bounds are infinite"
        )
    return (
        f"certificate: k = {cert.k:.4g}, c_tilde = {cert.c_tilde:.4g}, c (corrected) = {cert.c_corrected:.4g}, "
        f"c (paper) = {cert.c_paper:.4g}"
    )


def certify_record(c: CertifyResult) -> dict:
    """``stages/certify.json``: the certificate (for a reader; ``load_run`` recomputes it) and the region."""
    return {"certificate": c.certificate.to_dict(), "region": region_record(c.region)}


def certify_from_record(
    ctx: StageContext, bounds: BoundsResult, control: ControlResult, rec: dict
) -> CertifyResult:
    """Rebuild the stage's result (``load_run``): the certificate recomputed, the region from its record."""
    cert = certificate_of(bounds, control)
    return CertifyResult(
        certificate=cert, region=region_from_record(ctx, bounds, control, cert, rec.get("region"))
    )
