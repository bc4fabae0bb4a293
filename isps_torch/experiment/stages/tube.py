"""Stage 5, certify (continued): the certified set by tubes -> ``certified_set.npz`` and
``stages/certify.json["certified_set"]`` (:mod:`isps_torch.certify.tube`; Theory, "Certified set by tubes").

:func:`compute_certified_set` builds the :class:`~isps_torch.certify.tube.CertifiedSet` of the run's controller, error
bounds, Lipschitz table, input and ball region; certifies ``certify.states`` uniform states of ``X`` (the
``certify`` stream); and simulates the first ``certify.reference_states`` of them with the true plant over the
config's horizon, step and input (RK4, trajectories frozen when they leave ``X``): the empirical stay-set the
certificate is compared with. A second set, certified for the input deviation of ``certified_input`` pairs,
is built when that family is asked for (cheap: it certifies no states here).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from ...bounds.monte_carlo import clopper_pearson
from ...certify import tube as _tube
from ...certify.tube import CertifiedSet
from ...certify.tube_check import REASONS, CertifiedSetError, StateCertificate, TubeSettings
from ...sim import TrajectoryStatus, simulate_pairs
from ...certify.pair_families import CERTIFIED_FAMILIES
from ...sim.pairs import split_evenly
from .common import F64, StageContext, stream_generator
from .inputs import region_inputs, v_hat_function
from .results import BoundsResult, CertifiedSetResult, ControlResult

#: The run-folder file of the certified set.
CERTIFIED_SET_FILE = "certified_set.npz"
#: The arrays of ``certified_set.npz``.
CERTIFIED_SET_KEYS = (
    "states", "certified", "stayed", "margin", "terminal_time", "reason", "steps", "in_ball", "reference_states",
    "tube_t", "tube_states", "tube_index",
)  # fmt: skip
#: Reference trajectories recorded for ``figures/tubes.png`` (certified states).
TUBE_FIGURE_TRAJECTORIES = 4


def set_inputs(cfg) -> tuple[list[float], float, float]:
    """``(v_hat_0, Delta, Delta_pairs)`` of the certified sets: ``Delta`` the time variation of ``sim.v_hat``
    (``||amplitude||``), ``Delta_pairs`` the largest ``||Delta||`` of input-perturbed pairs (the region's,
    :func:`~isps_torch.experiment.stages.inputs.region_inputs`)."""
    v0, delta, pairs_dev = region_inputs(cfg)
    return v0, max(delta - pairs_dev, 0.0), pairs_dev


def tube_settings(cfg) -> TubeSettings:
    c = cfg.certify
    return TubeSettings(block_tube=c.block_tube, max_step=c.max_step, levels=c.levels, max_steps=c.max_steps)


def tube_error_bounds(cfg, bounds: BoundsResult) -> list[float | None]:
    """The model-error bounds of the tubes (``certify.error_bound``): the certificate's ``ē_i``, or (the
    default) ``max(ē_i, (1 + certify.error_margin) · max ||f_i - mu_i||)`` with the maximum over the Monte
    Carlo states: the tube argument needs ``||f_i - mu_i|| <= ē_i`` at every state a trajectory visits, and a
    bound at probability ``p`` fails on a share ``1 - p`` of ``X`` (an estimate of the supremum, like the
    Lipschitz constants)."""
    eb = list(bounds.error_bounds)
    sampled = (bounds.mc or {}).get("max_error")
    if cfg.certify.error_bound == "certificate" or not sampled:
        return eb
    grow = 1.0 + cfg.certify.error_margin
    return [
        None if b is None else max(float(b), grow * float(sampled.get(str(i), 0.0)))
        for i, b in enumerate(eb, start=1)
    ]


def compute_certified_set(
    ctx: StageContext, bounds: BoundsResult, control: ControlResult, region, local=None, ball_record=None
) -> CertifiedSetResult | None:
    """The certified set, its states' certificate and the empirical stay-set (``None``: ``certify.enabled``
    is false). ``local``: the run's :class:`~isps_torch.experiment.stages.local_bounds.LocalBounds` (the
    ladder of boxes of ``certify.local_bounds.scales``), ``ball_record`` the ball's local record."""
    cc = ctx.cfg.certify
    if not cc.enabled:
        return None
    v0, amp, pairs_dev = set_inputs(ctx.cfg)
    boxes, emap = [], None
    if local is not None and region is not None and cc.local_bounds.scales:
        with ctx.timed("local_bounds"):
            boxes = local.ladder(region.x_star, cc.local_bounds.scales)
    if local is not None and region is not None and region.certified and cc.local_bounds.along_tubes.enabled:
        with ctx.timed("error_map"):
            emap = local.error_map()
    common = dict(
        error_bounds=tube_error_bounds(ctx.cfg, bounds),
        lipschitz=control.lipschitz,
        v_hat=v0,
        region=region if region is not None and region.input_deviation >= amp + pairs_dev else None,
        settings=tube_settings(ctx.cfg),
    )
    with ctx.timed("certified_set_setup"):
        cset = CertifiedSet(control.controller, input_deviation=amp, local_boxes=boxes, error_map=emap, **common)
        input_set = None
        if "certified_input" in ctx.cfg.sim.families:
            input_set = CertifiedSet(control.controller, input_deviation=amp + pairs_dev, **common)
    system = ctx.system
    lo, hi = system.box(dtype=F64)
    gen = stream_generator(ctx.cfg.seed, "certify")
    states = lo + (hi - lo) * torch.rand(cc.states, system.d, generator=gen, dtype=F64)
    with ctx.timed("certified_set"):
        cert, levels = cset.certify_levels(states, progress=ctx.progress)
    cert = _to_cpu(cert)
    check_certified_supply(ctx, cert)
    R = reference_count(ctx)
    stayed, recorded, stay_s = reference_stay_set(ctx, control, states[:R], cert)
    result = CertifiedSetResult(
        set=cset, input_set=input_set, certificate=cert, stayed=stayed, reference_states=R,
        stay_seconds=stay_s, ball=ball_membership(cset, states), **recorded,
        levels=levels.cpu() if local is not None else None,
        local_bounds=None if local is None else {"ball": ball_record, "boxes": local.records,
                                                 "error_map": local.map_record},
    )  # fmt: skip
    ctx.log(certified_set_line(result, ctx.cfg.certify.confidence))
    write_certified_set(ctx, result)
    return result


def reference_count(ctx: StageContext) -> int:
    """``certify.reference_states``, or 0 when there is no plant to simulate them with (a structure-only
    system without ``evaluation.plant``: the stay-set is skipped, ``ctx.skipped`` says why)."""
    R = ctx.cfg.certify.reference_states
    if R > 0 and ctx.plant is None:
        from .system import skipped_stages

        ctx.skipped["stay_set"] = skipped_stages(ctx.cfg, ctx.system, None)["stay_set"]
        ctx.log(f"stay-set skipped: {ctx.skipped['stay_set']}")
        return 0
    return R


def certified_states_needed(cfg) -> int:
    """The certified states the ``certified*`` families of ``sim.families`` need for their share of
    ``sim.pairs`` (two per ``certified`` pair, one per ``certified_near`` or ``certified_input`` pair, the near
    partners not counted): 0 without those families."""
    fams = list(cfg.sim.families)
    shares = split_evenly(cfg.sim.pairs, len(fams))
    return sum(
        (2 if f == "certified" else 1) * m
        for f, m in zip(fams, shares, strict=True)
        if f in CERTIFIED_FAMILIES
    )


def check_certified_supply(ctx: StageContext, cert: StateCertificate, delta: float = 1e-9) -> None:
    """Right after certifying (before the reference simulation): can the set give the ``certified*`` pairs?

    Empty (none of the ``certify.states`` is certified), or provably too small (the Clopper–Pearson upper bound
    of the certified fraction times the sampling budget is below the states needed): ``certify.missing: error``
    fails here, naming the keys; ``skip`` logs it and the draw gives the pairs the set can.
    """
    cfg = ctx.cfg
    need = certified_states_needed(cfg)
    if need == 0:
        return
    k, S = int(cert.certified.sum()), len(cert)
    wanted = [f for f in cfg.sim.families if f in CERTIFIED_FAMILIES]
    why = f" ({cert.why_none})" if cert.why_none else ""
    upper, budget = clopper_pearson(k, S, delta=delta)[1], _tube.SAMPLE_BUDGET
    if k == 0:
        what = (
            f"sim.families {wanted} ask for certified pairs, but none of the certify.states = {S} states is "
            f"certified{why}"
        )
    elif upper * budget < need:
        what = (
            f"sim.families {wanted} ask for {need} certified states (sim.pairs = {cfg.sim.pairs}), but only "
            f"{k} of the certify.states = {S} states are certified: the certified fraction is at most "
            f"{upper:.3g}, too small for {need} states in {budget} candidates"
        )
    else:
        return
    if cfg.certify.missing == "error":
        raise CertifiedSetError(f"{what}; certify.missing: skip draws the pairs the set can give instead")
    ctx.log(f"certified set: {what}; the pairs the set can give are drawn (certify.missing: skip)")


def _to_cpu(cert: StateCertificate) -> StateCertificate:
    return StateCertificate(
        **{
            k: getattr(cert, k).cpu()
            for k in ("states", "certified", "margin", "terminal_time", "reason_code", "steps")
        },
        why_none=cert.why_none,
        seconds=cert.seconds,
    )


def ball_membership(cset: CertifiedSet, states: torch.Tensor) -> torch.Tensor:
    """``(S,)`` bool: the states in the ball region ``R_r`` (none without a certified region)."""
    region = cset.region
    if not region.certified:
        return torch.zeros(states.shape[0], dtype=torch.bool)
    return region.contains(states.to(cset.device)).cpu()


def reference_stay_set(ctx: StageContext, control: ControlResult, ref: torch.Tensor, cert: StateCertificate):
    """Simulate the reference states with the true plant (``ctx.plant``: the system, or the evaluation plant;
    the config's ``sim.dt``, ``sim.t_final`` and input): ``(stayed (S,) bool, recorded trajectories, seconds)``; a trajectory is frozen when it leaves
    ``X`` (``stop_on_exit``), so ``stayed`` is "never outside ``X`` and always finite"."""
    S, R = len(cert), ref.shape[0]
    stayed = torch.zeros(S, dtype=torch.bool)
    empty = {"tube_t": torch.zeros(0, dtype=F64), "tube_states": torch.zeros(0, 0, ctx.system.d, dtype=F64),
             "tube_index": torch.zeros(0, dtype=torch.int64)}  # fmt: skip
    if R == 0:
        return stayed, empty, 0.0
    sc = ctx.cfg.sim
    # the reference states as pairs (first half, second half): trajectory statuses are per state
    half = (R + 1) // 2
    xa, xb = ref[:half], ref[half:]
    if xb.shape[0] < half:  # an odd count: the last state is simulated twice
        xb = torch.cat([xb, ref[-1:]])
    certified_a = torch.nonzero(cert.certified[:half]).flatten()[:TUBE_FIGURE_TRAJECTORIES]
    v_fn, _ = v_hat_function(sc, ctx.device)
    controller = control.controller.to(ctx.device)
    t0 = time.perf_counter()
    with ctx.timed("stay_set"):
        sim = simulate_pairs(
            ctx.plant, controller, xa.to(ctx.device), xb.to(ctx.device), v_fn, t_final=sc.t_final,
            dt=sc.dt, stop_on_exit=True, progress=ctx.progress, record_states=certified_a.tolist(),
            state_every=sc.save_every, chunk_size=sc.chunk_size,
        )  # fmt: skip
    seconds = time.perf_counter() - t0
    ok = int(TrajectoryStatus.OK)
    both = torch.cat([sim.status_a.cpu() == ok, sim.status_b.cpu() == ok])[:R]
    stayed[:R] = both
    recorded = {
        "tube_t": sim.state_t.cpu(),
        "tube_states": sim.states[:, :, 0].cpu(),  # (T_s, K, d): trajectory a of each recorded pair
        "tube_index": certified_a,
    }
    return stayed, recorded, seconds


# ------------------------------------------------------------------------------------------ summaries
def certified_set_summary(r: CertifiedSetResult, confidence: float) -> dict[str, Any]:
    """The certified set's entries of ``metrics.json["certified_set"]`` (the pair counts are the simulate
    stage's, :func:`~isps_torch.experiment.stages.simulate.certified_counts`)."""
    cert, R = r.certificate, r.reference_states
    S = len(cert)
    certified = cert.certified
    ref_cert, ref_stay = certified[:R], r.stayed[:R]
    stayed = int(ref_stay.sum())
    tt = cert.terminal_time[certified]

    def cp(k: int, m: int):
        return list(clopper_pearson(k, m, confidence=confidence)) if m > 0 else None

    return {
        "method": "tube",
        "states": S,
        "certified": int(certified.sum()),
        "volume_fraction": cp(int(certified.sum()), S),
        "reference_states": R,
        "stayed": stayed,
        "stay_fraction": cp(stayed, R),
        "coverage": cp(int((ref_cert & ref_stay).sum()), stayed),
        "certified_but_left": int((ref_cert & ~ref_stay).sum()),
        "ball_volume_fraction": cp(int(r.ball.sum()), S),
        "terminal_time_median": float(tt.median()) if tt.numel() else None,
        "seconds": round(cert.seconds, 4),
        "stay_seconds": round(r.stay_seconds, 4),
    }


def certified_set_detail(r: CertifiedSetResult) -> dict[str, Any]:
    """``metrics.json["certified_set_detail"]``: the set's constants and settings, the reasons, the steps."""
    cert = r.certificate
    steps = cert.steps[cert.certified]
    return {
        **{k: v for k, v in r.set.to_dict().items() if k not in ("region", "lipschitz", "error_map")},
        # the map's cells stay in the set's record (stages/certify.json); here its grid and range
        "error_map": None if r.set.error_map is None else r.set.error_map.summary(),
        "reasons": cert.counts(),
        "steps_median": float(steps.double().median()) if steps.numel() else None,
        "steps_max": int(cert.steps.max()) if len(cert) else 0,
        "ball_not_certified": int((r.ball & ~cert.certified).sum()),
        "local_bounds": _local_detail(r),
        "input_set": None if r.input_set is None else {
            "input_deviation": r.input_set.input_deviation, "tube_limit": _jf(r.input_set.tube_limit),
            "why_none": r.input_set.why_none,
        },
    }  # fmt: skip


def _local_detail(r: CertifiedSetResult) -> dict[str, Any] | None:
    """The local bounds (``certify.local_bounds``): the ball's, each box's, and which bounds certified how many
    states (``certified_by``: ``"X"`` the bounds over ``X``, ``"s=<scale>"`` a box of the ladder, ``"along_tubes"``
    the map of the bounds along each tube)."""
    if r.local_bounds is None:
        return None
    names = ["X"] + [f"s={b.scale:g}" for b in r.set.local_boxes]
    if r.set.path_check is not None:
        names.append("along_tubes")
    counts = torch.bincount((r.levels + 1).clamp_min(0), minlength=len(names) + 1).tolist()[1:]
    return {**r.local_bounds, "certified_by": dict(zip(names, counts, strict=False))}


def _jf(v: float) -> float | None:
    return v if math.isfinite(v) else None


def certified_set_line(r: CertifiedSetResult, confidence: float) -> str:
    s = certified_set_summary(r, confidence)
    vf = s["volume_fraction"]
    head = f"certified set (tube): {s['certified']} of {s['states']} states, volume fraction [{vf[0]:.4f}, {vf[1]:.4f}]"
    if r.certificate.why_none:
        head += f" ({r.certificate.why_none})"
    if s["reference_states"]:
        cov = s["coverage"]
        cov_s = f"[{cov[0]:.4f}, {cov[1]:.4f}]" if cov else "n/a (none stayed)"
        head += (
            f"; stay-set {s['stayed']} of {s['reference_states']} reference states, coverage {cov_s}, "
            f"{s['certified_but_left']} certified but left X"
        )
    return head + f"; {s['seconds']:.3g} s (simulating the reference: {s['stay_seconds']:.3g} s)"


# ------------------------------------------------------------------------------------------ files
def write_certified_set(ctx: StageContext, r: CertifiedSetResult) -> None:
    """``certified_set.npz``: ``states`` ``(S, d)`` (the reference states first), ``certified``, ``stayed``
    (false beyond the reference), ``margin``, ``terminal_time`` (``inf`` where not certified), ``reason``,
    ``steps``, ``in_ball``, and the recorded reference trajectories of ``figures/tubes.png``."""
    if ctx.run is None:
        return
    c = r.certificate
    ctx.run.write_npz(
        CERTIFIED_SET_FILE,
        states=c.states.numpy(),
        certified=c.certified.numpy(),
        stayed=r.stayed.numpy(),
        margin=c.margin.numpy(),
        terminal_time=c.terminal_time.numpy(),
        reason=np.array(c.reason),
        steps=c.steps.numpy(),
        in_ball=r.ball.numpy(),
        reference_states=np.array(r.reference_states),
        tube_t=r.tube_t.numpy(),
        tube_states=r.tube_states.numpy(),
        tube_index=r.tube_index.numpy(),
    )


def certified_set_record(r: CertifiedSetResult | None) -> dict | None:
    """``stages/certify.json["certified_set"]``: the sets (rebuilt by :func:`certified_set_from_record`) and
    the timings; the per-state arrays are in ``certified_set.npz``."""
    if r is None:
        return None
    return {
        "set": r.set.to_dict(),
        "input_set": None if r.input_set is None else r.input_set.to_dict(),
        "seconds": r.certificate.seconds,
        "stay_seconds": r.stay_seconds,
        "why_none": r.certificate.why_none,
    }


def certified_set_from_record(ctx: StageContext, control: ControlResult, rec: dict | None, arrays):
    """Rebuild :class:`CertifiedSetResult` from its record and ``certified_set.npz`` (``load_run``): the
    sets are rebuilt (cheap), the states' certificate and the stay-set read back, nothing recomputed."""
    if rec is None or not ctx.cfg.certify.enabled:
        return None
    ctrl = control.controller
    cset = CertifiedSet.from_dict(rec["set"], ctrl)
    input_set = None if rec.get("input_set") is None else CertifiedSet.from_dict(rec["input_set"], ctrl)
    codes = torch.tensor([REASONS.index(str(v)) for v in arrays["reason"]], dtype=torch.int64)
    cert = StateCertificate(
        states=torch.from_numpy(arrays["states"]),
        certified=torch.from_numpy(arrays["certified"]),
        margin=torch.from_numpy(arrays["margin"]),
        terminal_time=torch.from_numpy(arrays["terminal_time"]),
        reason_code=codes,
        steps=torch.from_numpy(arrays["steps"]),
        why_none=rec.get("why_none"),
        seconds=float(rec["seconds"]),
    )
    return CertifiedSetResult(
        set=cset, input_set=input_set, certificate=cert, stayed=torch.from_numpy(arrays["stayed"]),
        reference_states=int(arrays["reference_states"]), stay_seconds=float(rec["stay_seconds"]),
        ball=torch.from_numpy(arrays["in_ball"]), tube_t=torch.from_numpy(arrays["tube_t"]),
        tube_states=torch.from_numpy(arrays["tube_states"]), tube_index=torch.from_numpy(arrays["tube_index"]),
    )  # fmt: skip
