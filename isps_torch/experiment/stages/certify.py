"""Stage 5, certify (Theorem 4.1, Theorem 4.1; §13 the certified region): ``k``, ``c~``, both bounds, and the
region's slot -> ``stages/certify.json``.

The certified invariant region (SPEC §13) is computed in :func:`compute_region`, after the certificate, from
the error bounds, the controller and its Lipschitz table; it returns the region object (``None``: not asked
for, or not computed) that :class:`CertifyResult.region` carries to the simulate stage (its ``region`` pair
family) and the report (its metrics and figures). Its JSON goes into ``stages/certify.json["region"]``
(:func:`region_record`), from which :func:`region_from_record` rebuilds it for ``load_run``.
"""

from __future__ import annotations

import math
from typing import Any

from ...certificate import Certificate, compute_certificate
from ...control.gains import GainCheck
from ...region import CertifiedRegion, certified_region
from .common import StageContext
from .results import BoundsResult, CertifyResult, ControlResult
from .tube import certified_set_from_record, certified_set_record, compute_certified_set


def certify(ctx: StageContext, bounds: BoundsResult, control: ControlResult) -> CertifyResult:
    """The certificate of Theorem 4.1 for the controller's gains and the bounds' ``ē_i``, and the region.

    Args:
        ctx: the run's :class:`StageContext`.
        bounds: the bounds stage's result.
        control: the control stage's result.

    Returns:
        The :class:`CertifyResult`.
    """
    with ctx.timed("certify"):
        cert = certificate_of(bounds, control)
        ctx.log(certificate_line(cert, control.check))
        region = compute_region(ctx, bounds, control, cert)
    certified = compute_certified_set(ctx, bounds, control, region)
    result = CertifyResult(certificate=cert, region=region, certified_set=certified)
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


def region_inputs(cfg) -> tuple[list[float], float, float]:
    """``(v_hat_0, Delta, Delta_pairs)`` the region is computed for (Theory: certified region).

    ``v_hat_0`` is ``sim.v_hat`` (its ``constant``, the mean of a sinusoidal input); ``Delta`` the largest
    ``||v_hat(t) - v_hat_0||`` it must allow: ``||amplitude||`` of a time-varying input plus ``Delta_pairs``,
    the largest ``||Delta||`` of ``region_input`` and ``certified_input`` pairs (``region.input_deviation``;
    default 0.1 when ``sim.families`` has one of them, else 0).
    """
    vc = cfg.sim.v_hat
    if isinstance(vc, list):
        v0, amp = list(vc), 0.0
    else:
        v0 = list(vc.constant)
        amp = 0.0
        if vc.amplitude is not None and vc.frequency > 0:
            amp = math.sqrt(math.fsum(a * a for a in vc.amplitude))
    pairs_dev = cfg.region.input_deviation
    if pairs_dev is None:
        pairs_dev = 0.1 if {"region_input", "certified_input"} & set(cfg.sim.families) else 0.0
    return [float(v) for v in v0], float(amp + pairs_dev), float(pairs_dev)


def compute_region(
    ctx: StageContext, bounds: BoundsResult, control: ControlResult, certificate: Certificate
) -> CertifiedRegion | None:
    """The certified invariant region (SPEC §13) from the error bounds, the controller and its Lipschitz
    table; ``None`` when ``region.enabled`` is false. Computed whether or not ``k > 0`` (it needs only
    ``k_a > 0``); a region that does not exist comes back with ``certified = False`` and ``why_none``."""
    if not ctx.cfg.region.enabled:
        return None
    return _region(ctx, control, list(bounds.error_bounds), control.lipschitz)


def _region(ctx: StageContext, control: ControlResult, error_bounds, lipschitz) -> CertifiedRegion:
    rc = ctx.cfg.region
    v0, delta, _ = region_inputs(ctx.cfg)
    with ctx.timed("region"):
        region = certified_region(
            control.controller,
            list(control.gains),
            list(error_bounds),
            lipschitz,
            v_hat=v0,
            input_deviation=delta,
            radius_fraction=rc.radius_fraction,
            face_points=rc.face_points,
            descent_steps=rc.descent_steps,
            grid_evaluations=rc.grid_evaluations,
            grid_tolerance=rc.grid_tolerance,
            lipschitz_samples=rc.lipschitz_samples,
            lipschitz_margin=rc.lipschitz_margin,
            volume_samples=rc.volume_samples,
            volume_confidence=rc.volume_confidence,
            seed=ctx.cfg.seed,
        )
    ctx.log(region.summary())
    return region


def region_record(region: object | None) -> Any:
    """The region's JSON for ``stages/certify.json`` (``None`` when there is none)."""
    if region is None:
        return None
    to_dict = getattr(region, "to_dict", None)
    return to_dict() if to_dict is not None else None


def region_from_record(
    ctx: StageContext, bounds: BoundsResult, control: ControlResult, certificate: Certificate, rec: Any
) -> CertifiedRegion | None:
    """Rebuild the region from :func:`region_record`'s JSON (``load_run``), with the controller attached;
    recomputed when ``ctx.cfg`` asks for another input (``sim.v_hat`` or the input deviation changed)."""
    if not ctx.cfg.region.enabled:
        return None
    if rec is None:
        return compute_region(ctx, bounds, control, certificate)
    return current_region(ctx, control, CertifiedRegion.from_dict(rec, controller=control.controller))


def current_region(
    ctx: StageContext, control: ControlResult, region: CertifiedRegion | None
) -> CertifiedRegion | None:
    """``region`` if it was computed for the input ``ctx.cfg`` asks for, else the region recomputed for it (a
    reused run with another ``sim.v_hat`` or input deviation; the ``ē_i`` and ``L`` table are the region's)."""
    if region is None or not ctx.cfg.region.enabled:
        return region
    if region.controller is None:
        region = region.with_controller(control.controller)
    v0, delta, _ = region_inputs(ctx.cfg)
    same_v = len(v0) == len(region.v_hat) and all(
        abs(a - b) <= 1e-12 * max(1.0, abs(b)) for a, b in zip(v0, region.v_hat, strict=True)
    )
    if same_v and abs(delta - region.input_deviation) <= 1e-12 * max(1.0, delta):
        return region
    ctx.log("region: recomputed for the new sim.v_hat / input deviation")
    return _region(ctx, control, region.error_bounds, [list(r) for r in region.lipschitz])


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
    return {
        "certificate": c.certificate.to_dict(),
        "region": region_record(c.region),
        "certified_set": certified_set_record(c.certified_set),
    }


def certify_from_record(
    ctx: StageContext, bounds: BoundsResult, control: ControlResult, rec: dict, arrays=None
) -> CertifyResult:
    """Rebuild the stage's result (``load_run``): the certificate recomputed, the region from its record, the
    certified set from its record and ``arrays`` (``certified_set.npz``)."""
    cert = certificate_of(bounds, control)
    certified = None
    if rec.get("certified_set") is not None and arrays is not None:
        certified = certified_set_from_record(ctx, control, rec["certified_set"], arrays)
    return CertifyResult(
        certificate=cert,
        region=region_from_record(ctx, bounds, control, cert, rec.get("region")),
        certified_set=certified,
    )
