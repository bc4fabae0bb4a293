"""Stage 5, certify (``docs/theory.md``: Theorem 4.1 and the certified region): ``k``, ``c~``, both bounds,
and the region's slot -> ``stages/certify.json``.

The certified invariant region (``docs/theory.md#the-certified-invariant-region``) is computed in
:func:`compute_region`, after the certificate, from the error bounds, the controller and its Lipschitz table;
it returns the region object (``None``: not asked for, or not computed) that :class:`CertifyResult.region`
carries to the simulate stage (its ``region`` pair family) and the report (its metrics and figures). Its JSON
goes into ``stages/certify.json["region"]`` (:func:`region_record`), from which :func:`region_from_record`
rebuilds it for ``load_run``."""

from __future__ import annotations

from typing import Any

from ...certify.certificate import Certificate, compute_certificate
from ...certify.region import CertifiedRegion, certified_region
from ...control.gains import GainCheck
from .common import StageContext
from .inputs import region_inputs
from .local_bounds import local_bounds_of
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
    local = local_bounds_of(ctx, bounds, control)
    ball_record = None
    if local is not None and region is not None and ctx.cfg.certify.local_bounds.ball:
        with ctx.timed("region_local"):
            region, ball_record = local.region(
                region, lambda eb: _region(ctx, control, eb, control.lipschitz, "region_local_rates")
            )
    certified = compute_certified_set(ctx, bounds, control, region, local, ball_record)
    scan = coverage_scan(ctx, bounds, control, certified, local)
    result = CertifyResult(certificate=cert, region=region, certified_set=certified, coverage_scan=scan)
    ctx.write_record("certify", certify_record(result))
    return result


def certificate_of(bounds: BoundsResult, control: ControlResult) -> Certificate:
    """:func:`~isps_torch.certify.certificate.compute_certificate` of the two stages' results (cheap, exact)."""
    return compute_certificate(
        list(control.gains),
        control.lipschitz,
        list(bounds.error_bounds),
        probability=bounds.probability_lower,
        probability_source=bounds.probability_source,
    )


def compute_region(
    ctx: StageContext, bounds: BoundsResult, control: ControlResult, certificate: Certificate
) -> CertifiedRegion | None:
    """The certified invariant region (``docs/theory.md#the-certified-invariant-region``) from the error
    bounds, the controller and its Lipschitz table; ``None`` when ``region.enabled`` is false. Computed
    whether or not ``k > 0`` (it needs only ``k_a > 0``); a region that does not exist comes back with
    ``certified = False`` and ``why_none``."""
    if not ctx.cfg.region.enabled:
        return None
    return _region(ctx, control, list(bounds.error_bounds), control.lipschitz)


def _region(
    ctx: StageContext, control: ControlResult, error_bounds, lipschitz, timing: str = "region"
) -> CertifiedRegion:
    rc = ctx.cfg.region
    v0, delta, _ = region_inputs(ctx.cfg)
    with ctx.timed(timing):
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
            lipschitz_method=ctx.cfg.controller.lipschitz.method,  # L_phi as the L_psi table
            lipschitz_tol=ctx.cfg.controller.lipschitz.tol,
            lipschitz_max_boxes=ctx.cfg.controller.lipschitz.max_boxes,
            volume_samples=rc.volume_samples,
            volume_confidence=rc.volume_confidence,
            seed=ctx.cfg.seed,
        )
    ctx.log(region.summary())
    return region


def coverage_scan(
    ctx: StageContext, bounds: BoundsResult, control: ControlResult, certified, local=None
) -> tuple[dict, ...]:
    """The tube certificate again for each ``B / ||mu||_k`` of ``bounds.uniform.coverage_scan``
    (``metrics.json["uniform_coverage"]``): the same states, the same controller and Lipschitz table, the ball
    region and the tubes with that ``B``'s ``ē_i`` (at the run's ``lambda`` and proven ``sigma_bar``,
    :func:`~isps_torch.experiment.stages.uniform_bounds.scan_error_bounds`); the stay-set is the run's (it does
    not depend on ``ē``). With the run's local bounds (``local``) the ball's bound over its enclosure and the map
    along the tubes are those of that ``B`` too (the same proven sups of ``sigma``, other ``eta``). Empty without
    a scan, a certified set or uniform bounds."""
    uc = ctx.cfg.bounds.uniform
    rec = (bounds.extra or {}).get("uniform_bounds")
    if uc is None or not uc.coverage_scan or certified is None or rec is None:
        return ()
    rows = []
    with ctx.timed("coverage_scan"):
        for c in uc.coverage_scan:
            rows.append(_scan_row(ctx, control, certified, rec, float(c), local))
            ctx.log(f"coverage scan: {_scan_line(rows[-1])}")
    return tuple(rows)


def _scan_row(ctx: StageContext, control: ControlResult, certified, rec: dict, c: float, local=None) -> dict:
    from ...bounds.monte_carlo import clopper_pearson  # noqa: PLC0415
    from ...certify.local_bounds import local_ball_region  # noqa: PLC0415
    from ...certify.tube import CertifiedSet  # noqa: PLC0415
    from .tube import set_inputs, tube_settings  # noqa: PLC0415
    from .uniform_bounds import scan_error_bounds, scan_etas  # noqa: PLC0415

    ebs, falsified = scan_error_bounds(rec, c, ctx.system.h)
    rkhs = {i: [c * m for m in e["mu_norm"]] for i, e in rec["per_subsystem"].items()}
    row: dict[str, Any] = {"relative": c, "rkhs_norm": rkhs, "error_bound": ebs, "falsified": falsified}
    keys = ("certified", "states", "volume_fraction", "coverage", "certified_but_left", "ball_radius", "along_tubes",
            "ball_error_bounds")
    if falsified:
        return {**row, **dict.fromkeys(keys)}
    v0, amp, pairs_dev = set_inputs(ctx.cfg)
    def compute(eb):
        return _region(ctx, control, eb, control.lipschitz, "coverage_scan_region")

    region = compute(ebs) if ctx.cfg.region.enabled else None
    emap = None
    if local is not None and region is not None:
        ball, emap = local.rescaled(scan_etas(rec, c)[0], ebs)
        if ctx.cfg.certify.local_bounds.ball and local.ball_sigma is not None:
            region, _ = local_ball_region(region, ball, compute, ctx.system.n)
        if not (region.certified and ctx.cfg.certify.local_bounds.along_tubes.enabled):
            emap = None
    cset = CertifiedSet(
        control.controller, input_deviation=amp, error_bounds=ebs, lipschitz=control.lipschitz, v_hat=v0,
        region=region if region is not None and region.input_deviation >= amp + pairs_dev else None,
        settings=tube_settings(ctx.cfg), error_map=emap,
    )  # fmt: skip
    cert0, R = certified.certificate, certified.reference_states
    cert, level = cset.certify_levels(cert0.states)
    ok = cert.certified.cpu()
    row["along_tubes"] = int((level == len(cset.local_sets) + 1).sum()) if cset.path_check is not None else None
    row["ball_error_bounds"] = list(cset.region.error_bounds) if cset.region.error_bounds_scope == "ball" else None
    stayed = certified.stayed[:R]
    conf = ctx.cfg.certify.confidence
    k, S, m = int(ok.sum()), len(ok), int(stayed.sum())
    return {
        **row,
        "certified": k,
        "states": S,
        "volume_fraction": list(clopper_pearson(k, S, confidence=conf)),
        "coverage": list(clopper_pearson(int((ok[:R] & stayed).sum()), m, confidence=conf)) if m else None,
        "certified_but_left": int((ok[:R] & ~stayed).sum()),
        "ball_radius": float(cset.region.radius) if cset.region.certified else None,
    }


def _scan_line(row: dict) -> str:
    head = f"B = {row['relative']:g} ||mu||_k"
    if row["falsified"]:
        return f"{head}: falsified by the data for {', '.join(row['falsified'])}"
    vf, cov = row["volume_fraction"], row["coverage"]
    text = (
        f"{head}: e_bar {[None if e is None else round(e, 5) for e in row['error_bound']]}, certified "
        f"{row['certified']} of {row['states']} ([{vf[0]:.4f}, {vf[1]:.4f}])"
    )
    if cov is not None:
        text += f", coverage of the stay-set [{cov[0]:.4f}, {cov[1]:.4f}], {row['certified_but_left']} certified but left"
    return text


def region_record(region: object | None) -> Any:
    """The region's JSON for ``stages/certify.json`` (``None`` when there is none)."""
    if region is None:
        return None
    to_dict = getattr(region, "to_dict", None)
    return to_dict() if to_dict is not None else None


def region_from_record(
    ctx: StageContext, bounds: BoundsResult, control: ControlResult, certificate: Certificate, rec: Any
) -> CertifiedRegion | None:
    """Rebuild the region from :func:`region_record`'s JSON (``load_run``), with the controller attached (a
    reused run whose input changed runs the certify stage again: ``load.certify_again``)."""
    if not ctx.cfg.region.enabled:
        return None
    if rec is None:
        return compute_region(ctx, bounds, control, certificate)
    return CertifiedRegion.from_dict(rec, controller=control.controller)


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
        "coverage_scan": list(c.coverage_scan),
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
        coverage_scan=tuple(rec.get("coverage_scan") or ()),
    )
