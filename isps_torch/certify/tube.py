"""The certified set by tubes: each initial state certified by a tube around its linear nominal ``ζ``-trajectory.

The certificate of Theorem 4.1 holds for trajectories that stay in the box ``X`` (the paper *assumes* ``X`` is
forward invariant, §2). The ball region :func:`~isps_torch.certify.region.certified_region` proves it for a ball in
``ζ`` around ``ζ*``, which covers little of ``X`` because ``φ(X)`` is thin and sheared. This module decides it
*state by state*: the nominal ``ζ̄(t) = ζ* + e^{At}(φ(x_0) - ζ*)``, the norm and block tubes around it, the step
from ``ζ`` to ``x``, the check interval by interval and the adaptive steps are derived in ``docs/theory.md``,
section "Certified set by tubes". Like the certificate, this holds with the probability attached to the error
bounds ``ē_i`` (Remark 4.3), and with the Lipschitz estimates ``L_{ψ_j ξ_k}`` of the certificate.

This module holds the set (:class:`CertifiedSet`: its inputs checked, the terminal ball, sampling, serialisation)
and the entry functions :func:`certified_set` and :func:`certify_states`; the radii of the tubes are
:mod:`~isps_torch.certify.tube_radii`'s, the check itself, its settings and its result
(:class:`~isps_torch.certify.tube_check.TubeSettings`, :class:`~isps_torch.certify.tube_check.StateCertificate`)
:mod:`~isps_torch.certify.tube_check`'s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from ..bounds.monte_carlo import clopper_pearson
from ..control.backstepping import BacksteppingController
from ..control.gains import LipschitzLike, lipschitz_table
from .coordinates import _zeta_matrix, zeta_equilibrium
from .error_map import ErrorBoundMap
from .local_bounds import LocalBox
from .region import CertifiedRegion, certified_region
from .roundoff import TubeRoundoff, apply_roundoff
from .set_points import region_rates
from .tube_check import REASONS, CertifiedSetError, StateCertificate, TubeCheck, TubeSettings
from .tube_path import PathTubeCheck
from .tube_radii import TubeRadii

F64 = torch.float64

#: The most candidates :meth:`CertifiedSet.sample` draws by default (its budget).
SAMPLE_BUDGET = 2_000_000

__all__ = ["SAMPLE_BUDGET", "CertifiedSet", "certified_set", "certify_states"]


def _as_v_hat(v_hat, n: int) -> Tensor:
    v = torch.as_tensor(v_hat, dtype=F64).flatten().cpu()
    if v.numel() == 1 and n > 1:
        v = v.expand(n).clone()
    if v.numel() != n or not bool(torch.isfinite(v).all()):
        raise ValueError(f"v_hat must hold n = {n} finite values, got {v.tolist()}")
    return v


def _check_error_bounds(error_bounds, unknown: Sequence[bool]) -> tuple[float | None, ...]:
    """``error_bounds`` checked against the plant: ``h`` entries, each a number ``>= 0`` (``+inf`` allowed) or
    ``None``, and ``None`` only where the plant marks ``f_i`` known (an unknown drift needs its bound)."""
    h = len(unknown)
    if isinstance(error_bounds, (str, bytes)) or not isinstance(error_bounds, Sequence):
        raise TypeError(f"error_bounds must be a sequence of h = {h} bounds, got {error_bounds!r}")
    if len(error_bounds) != h:
        raise ValueError(
            f"error_bounds must hold h = {h} bounds (one per subsystem), got {len(error_bounds)}"
        )
    out: list[float | None] = []
    for i, (b, unk) in enumerate(zip(error_bounds, unknown, strict=True)):
        if b is None:
            if unk:
                raise ValueError(
                    f"error_bounds[{i}] is None (a known drift), but the plant marks f_{i + 1} unknown: give "
                    "its model-error bound"
                )
            out.append(None)
            continue
        if (
            isinstance(b, bool)
            or not isinstance(b, (int, float))
            and not (isinstance(b, Tensor) and b.numel() == 1)
        ):
            raise ValueError(f"error_bounds[{i}] must be a number >= 0 or None, got {b!r}")
        v = float(b)
        if not v >= 0:
            raise ValueError(f"error_bounds[{i}] must be a number >= 0 (+inf allowed), got {b!r}")
        out.append(v)
    return tuple(out)


class CertifiedSet:
    """The set of initial states that the tube certificate proves stay in ``X`` forever (module docstring).

    Built once from the certificate's inputs (cheap: a few small matrix exponentials and an eigendecomposition);
    :meth:`certify` decides states in batches, :meth:`contains` is its boolean view, :meth:`sample` draws
    certified states by rejection from ``X``.

    Args:
        controller: the backstepping controller (``φ`` = its ``transform``, ``φ^{-1}`` by its virtual controls).
        error_bounds: per subsystem ``ē_i`` (``None``/``0`` where ``f_i`` is known), as for the certificate.
        lipschitz: the ``L_{ψ_j ξ_k}`` table (or a :class:`~isps_torch.control.PsiLipschitz`).
        v_hat: ``υ̂_0`` ``(n,)``, the constant input (or the centre of a time-varying one).
        input_deviation: ``Δ ≥ 0``: the certificate holds for every input with ``‖υ̂(t) - υ̂_0‖ ≤ Δ``.
        region: the certified ball region of the terminal condition, computed for the same ``υ̂_0`` and an
            input deviation ``≥ Δ``; ``None``: computed here (:func:`~isps_torch.certify.region.certified_region`).
            A region that is not certified leaves only ``terminal`` failures (with :attr:`why_none`).
        lower, upper: the box ``X`` (default: the system's).
        settings: :class:`TubeSettings`.
        local_boxes: :class:`~isps_torch.certify.local_bounds.LocalBox` es ``S ⊂ X`` with error bounds proven on
            them (``docs/theory.md``, "Local model-error bounds"): a state the bounds over ``X`` leave undecided
            is certified by the first box whose tube, with that box's bounds, stays in the box.
        roundoff: the check's round-off bound already computed for these same inputs (:meth:`from_dict` passes
            the set's record, so that a rebuilt set does not bound it again); ``None``: bounded here.
        error_map: an :class:`~isps_torch.certify.error_map.ErrorBoundMap` of bounds per cell of ``X``
            (``docs/theory.md``, "Local model-error bounds", *Along each tube*): a state that the bounds over
            ``X`` and the local boxes leave uncertified is checked again with each interval's forcing from the map
            (:class:`~isps_torch.certify.tube_path.PathTubeCheck`).

    Examples:
        >>> import torch, isps_torch as ip
        >>> plant = ip.maglev_system()
        >>> ctrl = ip.BacksteppingController(plant, list(plant.drifts), [1.5, 3.0, 12.0])  # exact model
        >>> cs = ip.CertifiedSet(ctrl, error_bounds=[None, 0.0, 0.0], lipschitz=[[1.5], [6.0, 5.0]],
        ...                      v_hat=[200.0])
        >>> cert = cs.certify(torch.tensor([[2.9, 0.1, 9.9], [4.5, 0.0, 9.8]], dtype=torch.float64))
        >>> cert.certified.tolist(), cert.reason
        ([True, False], ['certified', 'outside'])
    """

    def __init__(
        self,
        controller: BacksteppingController,
        *,
        error_bounds: Sequence[float | None],
        lipschitz: LipschitzLike,
        v_hat: Tensor | Sequence[float] | float,
        input_deviation: float = 0.0,
        region: CertifiedRegion | None = None,
        lower: Sequence[float] | Tensor | None = None,
        upper: Sequence[float] | Tensor | None = None,
        settings: TubeSettings | None = None,
        local_boxes: Sequence = (),
        roundoff: TubeRoundoff | None = None,
        error_map: ErrorBoundMap | None = None,
    ) -> None:
        if not isinstance(controller, BacksteppingController):
            raise TypeError(f"controller must be a BacksteppingController, got {type(controller).__name__}")
        settings = TubeSettings() if settings is None else settings
        if not isinstance(settings, TubeSettings):
            raise TypeError(f"settings must be a TubeSettings, got {type(settings).__name__}")
        system = controller.system
        h, n, d = controller.h, controller.n, controller.d
        self.controller, self.settings = controller, settings
        self.h, self.n, self.d = h, n, d
        self.device = controller.gains.device
        slo, shi = system.box(device=self.device, dtype=F64)
        lo = slo if lower is None else torch.as_tensor(lower, dtype=F64, device=self.device).flatten()
        hi = shi if upper is None else torch.as_tensor(upper, dtype=F64, device=self.device).flatten()
        if lo.numel() != d or hi.numel() != d or not bool((hi > lo).all()):
            raise ValueError(
                f"the box must have d = {d} entries with lower < upper, got {lo.tolist()}, {hi.tolist()}"
            )
        self.lower, self.upper = lo, hi
        delta = float(input_deviation)
        if not (math.isfinite(delta) and delta >= 0):
            raise ValueError(f"input_deviation must be finite and >= 0, got {input_deviation!r}")
        self.input_deviation = delta
        self.v_hat = _as_v_hat(v_hat, n)
        gains = [float(g) for g in controller.gains.tolist()]
        self.gains = tuple(gains)
        couplings = [float(b) for b in system.couplings]
        self.error_bounds = _check_error_bounds(error_bounds, system.unknown)
        table = lipschitz_table(lipschitz, h)
        self.lipschitz = table
        self.tube_radii = TubeRadii(
            gains, couplings, table, self.error_bounds, delta, block_tube=settings.block_tube,
            max_step=settings.max_step, levels=settings.levels, device=self.device,
        )  # fmt: skip
        #: ``W_i``, ``ω`` (the norm of the block forcing ``(W_1, …, W_h + Δ)``), ``λ_min`` and ``τ_0`` of the tube
        self.W_i, self.omega = self.tube_radii.W_i, self.tube_radii.omega
        self.lambda_min, self.max_step = self.tube_radii.lambda_min, self.tube_radii.max_step
        self.A = _zeta_matrix(gains, couplings, n)
        self.zeta_star = zeta_equilibrium(gains, couplings, self.v_hat, n)

        if region is None:
            region = certified_region(
                controller, gains, list(error_bounds), table, lo, hi, self.v_hat, input_deviation=delta
            )
        if not isinstance(region, CertifiedRegion):
            raise TypeError(f"region must be a CertifiedRegion, got {type(region).__name__}")
        if region.d != d:
            raise ValueError(f"the region has d = {region.d}, the controller d = {d}")
        self.region = region if region.controller is not None else region.with_controller(controller)
        #: whether the terminal ball is invariant under this set's error bounds (its states certified at T = 0)
        self.ball_invariant = False
        self.why_none = self._why_none()
        self._check = TubeCheck(
            controller, lo, hi, self.zeta_star, self.A, self.tube_radii, settings,
            radius=self.radius, ball_invariant=self.ball_invariant, why_none=self.why_none,
        )  # fmt: skip
        # round-off of the check bounded (or taken from the set's record), atol raised to it (roundoff.py)
        self.roundoff = apply_roundoff(self, roundoff)
        self.local_boxes = tuple(local_boxes)
        self.local_sets = tuple(self._local_set(b) for b in self.local_boxes)
        self.error_map = error_map
        #: the check with the bounds along each tube (``error_map``), ``None`` without one or a terminal ball
        self.path_check: PathTubeCheck | None = None
        if error_map is not None and self.radius is not None and self.ball_invariant and self.tube_radii.C is not None:
            self.path_check = PathTubeCheck(
                self._check, error_map, self.error_bounds, self.lipschitz, self.input_deviation
            )

    def _local_set(self, box) -> CertifiedSet:
        """The set of one local box: the same controller, table, input and ball, the box's bounds and box."""
        lo = torch.as_tensor(box.lower, dtype=F64, device=self.device)
        hi = torch.as_tensor(box.upper, dtype=F64, device=self.device)
        if lo.shape != self.lower.shape or hi.shape != self.upper.shape:
            raise ValueError(f"a local box must have d = {self.d} entries, got {box.lower}, {box.upper}")
        if not bool(((lo >= self.lower) & (hi <= self.upper) & (lo < hi)).all()):
            raise ValueError(f"a local box must lie in X with lower < upper, got {box.lower}, {box.upper}")
        return CertifiedSet(
            self.controller, error_bounds=list(box.error_bounds), lipschitz=self.lipschitz, v_hat=self.v_hat,
            input_deviation=self.input_deviation, region=self.region, lower=lo, upper=hi, settings=self.settings,
        )  # fmt: skip

    @property
    def check(self) -> TubeCheck:
        """The set's :class:`~isps_torch.certify.tube_check.TubeCheck` (its step exponentials and tolerance)."""
        return self._check

    # ------------------------------------------------------------------ the terminal ball
    def _why_none(self) -> str | None:
        r = self.region
        if self.tube_radii.C is None:
            return "an infinite Lipschitz constant L_psi: no tube can be mapped back to x"
        if not math.isfinite(self.omega):
            return "an infinite error bound: the tube is infinite"
        if not r.certified or r.radius is None:
            return f"no certified region for the terminal condition ({r.why_none})"
        zs = torch.tensor(r.zeta_star, dtype=F64)
        if not torch.allclose(zs, self.zeta_star, rtol=1e-9, atol=1e-12):
            raise ValueError(
                f"the region was computed for zeta* = {list(r.zeta_star)}, this set for "
                f"{self.zeta_star.tolist()} (v_hat {self.v_hat.tolist()}): compute both for the same v_hat"
            )
        if r.input_deviation < self.input_deviation * (1 - 1e-12):
            raise ValueError(
                f"the region allows an input deviation of {r.input_deviation:.6g} < {self.input_deviation:.6g}"
                " asked of the tube: compute the region with input_deviation >= the tube's"
            )
        # the ball must be invariant under error bounds that hold on it (r >= r_inf of them): this set's, or
        # the region's own where they were proven on an enclosure of the ball (local bounds)
        ball_bounds = list(r.error_bounds) if r.error_bounds_scope == "ball" else list(self.error_bounds)
        _, _, _, r_inf = region_rates(self.gains, self.lipschitz, ball_bounds,
                                      input_deviation=r.input_deviation)  # fmt: skip
        if r_inf > r.radius:
            return (
                f"the ball's radius {r.radius:.4g} is below r_inf = {r_inf:.4g} of these error bounds: it is not "
                "invariant under them (recompute the region with the same error bounds)"
            )
        self.ball_invariant = True
        if self.tube_limit >= r.radius:
            return (
                f"the tube's limit {self.tube_limit:.4g} is not below the region's radius {r.radius:.4g}: no "
                "nominal trajectory can bring it into the terminal ball (shrink the error bounds or raise "
                "the gains)"
            )
        return None

    @property
    def radius(self) -> float | None:
        """The radius ``r`` of the terminal ball (``None`` without a certified region)."""
        return self.region.radius if self.region.certified else None

    @property
    def tube_limit(self) -> float:
        """``lim_{t→∞}`` of the deviation bound ``‖δ‖_{bound}(t)`` (``+inf`` when it grows without bound)."""
        return float(self.deviation_bound(torch.tensor([math.inf], dtype=F64))[0])

    # ------------------------------------------------------------------ the tube radii (TubeRadii)
    def block_radii(self, t: Tensor | float, delta: Tensor | float | None = None) -> Tensor:
        """``ρ_i(t) = min(ρ(t), p_i(t))`` ``t.shape + (h,)``: bounds on ``‖ζ_i(t) - ζ̄_i(t)‖`` while the
        trajectory is in ``X`` (``p`` only with ``block_tube``). ``delta`` replaces the set's ``Δ`` (broadcast
        with ``t``: a bound for another input deviation, e.g. per pair)."""
        return self.tube_radii.radii(t, delta)[1]

    def deviation_bound(self, t: Tensor | float, delta: Tensor | float | None = None) -> Tensor:
        """The bound ``min(ρ(t), ‖(ρ_i(t))_i‖)`` on ``‖ζ(t) - ζ̄(t)‖`` (``t.shape``)."""
        return self.tube_radii.deviation_bound(t, delta)

    def state_radii(self, t: Tensor | float, delta: Tensor | float | None = None) -> Tensor:
        """``σ_i(t)`` ``(..., h)``: bounds on ``‖ξ_i(t) - ξ̄_i(t)‖`` by the block recursion (``+inf`` with an
        infinite Lipschitz constant)."""
        return self.tube_radii.state_radii(t, delta)

    def nominal(self, x0: Tensor, t: Tensor | Sequence[float]) -> Tensor:
        """``ζ̄(t)`` ``(T, S, d)`` for initial states ``x0`` ``(S, d)`` and times ``t`` ``(T,)``."""
        x0 = self._check.check_states(x0)
        tt = torch.as_tensor(t, dtype=F64, device=self.device).reshape(-1)
        with torch.no_grad():
            eps0 = self.controller.transform(x0) - self.zeta_star.to(self.device)
        expm = torch.linalg.matrix_exp(self.A.to(self.device).unsqueeze(0) * tt.view(-1, 1, 1))
        return self.zeta_star.to(self.device) + torch.einsum("tij,sj->tsi", expm, eps0)

    # ------------------------------------------------------------------ the check (TubeCheck)
    def certify(self, x0: Tensor, *, progress: bool = False) -> StateCertificate:
        """Decide every state of ``x0`` ``(S, d)`` (module docstring); never NaN.

        Args:
            x0: initial states ``(S, d)``; states outside ``X`` are rejected (``outside``), never an error.
            progress: a progress bar over the decided states.

        Returns:
            A :class:`StateCertificate` (on the controller's device).
        """
        return self.certify_levels(x0, progress=progress)[0]

    def certify_levels(self, x0: Tensor, *, progress: bool = False) -> tuple[StateCertificate, Tensor]:
        """:meth:`certify`, and which bounds certified each state: ``(S,)`` int64, ``0`` the bounds over ``X``,
        ``k >= 1`` the ``k``-th local box, ``len(local_boxes) + 1`` the bounds along the tube (``error_map``),
        ``-1`` not certified. The local boxes, then the map, are tried in order on the states still undecided
        (each is a certificate of its own: its tube stays where its bounds hold; ``docs/theory.md``, "Local
        model-error bounds")."""
        x0 = self._check.check_states(x0)
        cert = self._check.certify(x0, progress=progress)
        level = torch.where(cert.certified, 0, -1).to(torch.int64)
        for k, sub in enumerate(self.local_sets, start=1):
            rows = torch.nonzero(~cert.certified).flatten()
            if rows.numel() == 0:
                break
            inside = ((x0[rows] >= sub.lower) & (x0[rows] <= sub.upper)).all(-1)
            rows = rows[inside]
            if rows.numel() == 0:
                continue
            part = sub._check.certify(x0[rows])
            won = rows[part.certified]
            cert = _merged(cert, part.subset(part.certified), won)
            level[won] = k
        if self.path_check is not None:
            rows = torch.nonzero(~cert.certified & (cert.reason_code != REASONS.index("outside"))).flatten()
            if rows.numel():
                part = self.path_check.certify(x0[rows], progress=progress)
                won = rows[part.certified]
                cert = _merged(cert, part.subset(part.certified), won)
                level[won] = len(self.local_sets) + 1
        return cert, level

    # ------------------------------------------------------------------ the set
    def contains(self, x: Tensor) -> Tensor:
        """``(S,)`` bool: whether each state of ``x`` ``(S, d)`` is certified."""
        return self.certify(x).certified

    def sample(
        self,
        count: int,
        generator: torch.Generator | None = None,
        *,
        max_candidates: int | None = None,
        delta: float = 1e-9,
    ) -> Tensor:
        """``count`` certified states ``(count, d)``, uniform over the certified set (rejection from ``X``).

        The candidates are drawn and certified in batches: the first of ``max(256, 4 count)``, each next one
        sized from the certified fraction measured so far (four times the last while none is certified).
        After each batch the Clopper–Pearson interval of the fraction (:func:`~isps_torch.bounds.clopper_pearson`
        at ``delta``) says whether the request can still be met: the sampling fails early only when even the
        interval's upper end times ``max_candidates`` is below ``count`` (the set is too small for the budget,
        at confidence ``1 - delta``), else when the budget is spent.

        Args:
            count: how many states.
            generator: seeds the candidate draws (uniform in ``X``).
            max_candidates: the most candidates drawn (``None``: :data:`SAMPLE_BUDGET`).
            delta: the error probability of the early "too small" verdict.

        Raises:
            CertifiedSetError: the set is too small for ``count`` states within ``max_candidates`` candidates;
                its ``found``, ``drawn`` and ``upper`` say how many certified states were found in how many
                candidates, and the upper confidence bound of the fraction.
        """
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise ValueError(f"count must be a non-negative integer, got {count!r}")
        max_candidates = SAMPLE_BUDGET if max_candidates is None else max_candidates
        if isinstance(max_candidates, bool) or not isinstance(max_candidates, int) or max_candidates < 1:
            raise ValueError(f"max_candidates must be a positive integer, got {max_candidates!r}")
        if not (isinstance(delta, float) and 0 < delta < 1):
            raise ValueError(f"delta must be a float in (0, 1), got {delta!r}")
        if count and (self.radius is None or not self.ball_invariant):  # no state can ever be certified
            err = CertifiedSetError(f"the certified set is empty: {self.why_none}")
            err.found, err.drawn, err.upper = 0, 0, 0.0
            raise err
        out, drawn, got, batch = [], 0, 0, min(max(256, 4 * count), max_candidates)
        while got < count:
            if drawn >= max_candidates:
                raise self._too_small(count, got, drawn, delta, "spent", max_candidates)
            m = min(batch, max_candidates - drawn)
            u = torch.rand(m, self.d, generator=generator, dtype=F64).to(self.device)
            x = self.lower + (self.upper - self.lower) * u
            keep = x[self.contains(x)]
            drawn += m
            out.append(keep)
            got += keep.shape[0]
            if got >= count:
                break
            _, upper = clopper_pearson(got, drawn, delta=delta)
            if upper * max_candidates < count:  # even the upper confidence bound cannot give `count`
                raise self._too_small(count, got, drawn, delta, "too small", max_candidates)
            # the rest at the measured fraction, with room (the fraction is an estimate); none yet: grow
            batch = 4 * m if got == 0 else max(256, math.ceil(1.5 * (count - got) / (got / drawn)))
        return torch.cat(out)[:count] if out else self.lower.new_zeros(0, self.d)

    def _too_small(
        self, count: int, got: int, drawn: int, delta: float, why: str, max_candidates: int
    ) -> CertifiedSetError:
        _, upper = clopper_pearson(got, drawn, delta=delta)
        extra = "" if self.why_none is None else f" ({self.why_none})"
        if why == "too small":
            head = (
                f"the certified set is too small for {count} states: {got} of {drawn} candidates from X are "
                f"certified, so the certified fraction is at most {upper:.3g} (confidence 1 - {delta:g}): more "
                f"than {count / max(upper, 1e-300):.3g} candidates would be needed, above max_candidates = "
                f"{max_candidates}"
            )
        else:
            head = (
                f"only {got} of {count} certified states in {drawn} candidates from X (the certified fraction is "
                f"about {got / max(drawn, 1):.3g}, at most {upper:.3g}; raise max_candidates)"
            )
        err = CertifiedSetError(head + extra)
        err.found, err.drawn, err.upper = got, drawn, upper
        return err

    def volume_fraction(
        self, samples: int = 20_000, *, generator: torch.Generator | None = None, confidence: float = 0.999
    ) -> tuple[float, float]:
        """Clopper–Pearson interval on ``vol(certified set) / vol(X)`` from ``samples`` uniform states."""
        u = torch.rand(samples, self.d, generator=generator, dtype=F64).to(self.device)
        return self.certify(self.lower + (self.upper - self.lower) * u).fraction(confidence)

    def to_dict(self) -> dict:
        """The set's inputs, settings and constants (strict JSON); :meth:`from_dict` rebuilds the set."""

        def jf(v):
            return v if v is not None and math.isfinite(v) else None

        st = self.settings
        return {
            "method": "tube",
            "error_bounds": [None if b is None else jf(b) for b in self.error_bounds],
            "lipschitz": [[jf(v) for v in row] for row in self.lipschitz],
            "lower": self.lower.tolist(),
            "upper": self.upper.tolist(),
            "settings": {
                "block_tube": st.block_tube,
                "max_step": st.max_step,
                "levels": st.levels,
                "max_steps": st.max_steps,
                "chunk_size": st.chunk_size,
                "rtol": st.rtol,
            },  # fmt: skip
            "region": self.region.to_dict(),
            "block_tube": self.settings.block_tube,
            "v_hat": self.v_hat.tolist(),
            "input_deviation": self.input_deviation,
            "zeta_star": self.zeta_star.tolist(),
            "W_i": [jf(w) for w in self.W_i],
            "omega": jf(self.omega),
            "lambda_min": self.lambda_min,
            "tube_limit": jf(self.tube_limit),
            "radius": jf(self.radius),
            "max_step": self.max_step,
            "levels": self.settings.levels,
            "min_step": float(self.tube_radii.taus[-1]),
            "max_steps": self.settings.max_steps,
            "rtol": self.settings.rtol,
            "why_none": self.why_none,
            "local_boxes": [b.to_dict() for b in self.local_boxes],
            "roundoff": self.roundoff.to_dict(),
            "error_map": None if self.error_map is None else self.error_map.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: dict, controller: BacksteppingController) -> CertifiedSet:
        """Rebuild a set from :meth:`to_dict` (cheap: nothing is estimated; the region comes from its record)."""
        table = [[math.inf if v is None else float(v) for v in row] for row in data["lipschitz"]]
        # strict JSON writes an infinite bound as null; null stands for "known" only where f_i is known
        unknown = controller.system.unknown
        bounds = [math.inf if b is None and unknown[i] else b for i, b in enumerate(data["error_bounds"])]
        return cls(
            controller,
            error_bounds=bounds,
            lipschitz=table,
            v_hat=data["v_hat"],
            input_deviation=float(data["input_deviation"]),
            region=CertifiedRegion.from_dict(data["region"], controller=controller),
            lower=data["lower"],
            upper=data["upper"],
            settings=TubeSettings(**data["settings"]),
            local_boxes=[
                LocalBox(
                    tuple(b["lower"]),
                    tuple(b["upper"]),
                    tuple(math.inf if v is None and unknown[i] else v for i, v in enumerate(b["error_bounds"])),
                    b.get("scale"),
                )
                for b in data.get("local_boxes") or []
            ],
            roundoff=TubeRoundoff.from_dict(data["roundoff"]) if data.get("roundoff") else None,
            error_map=ErrorBoundMap.from_dict(data["error_map"]) if data.get("error_map") else None,
        )

    def tube_reference(self, key: Tensor | None = None):
        """The :class:`~isps_torch.sim.TubeReference` that tracks this set's tube along a simulation
        (``key`` ``(P, 2)``: the input deviation of each trajectory's tube; ``None``: this set's ``Δ``)."""
        from ..sim.tracking import TubeReference

        if key is None:
            return TubeReference(
                self.zeta_star, self.A, lambda t, k: self.deviation_bound(torch.full_like(k, float(t)))
            )
        return TubeReference(
            self.zeta_star, self.A, lambda t, k: self.deviation_bound(torch.full_like(k, float(t)), k), key
        )


def certified_set(
    controller: BacksteppingController,
    *,
    error_bounds: Sequence[float | None],
    lipschitz: LipschitzLike,
    v_hat: Tensor | Sequence[float] | float,
    input_deviation: float = 0.0,
    region: CertifiedRegion | None = None,
    settings: TubeSettings | None = None,
) -> CertifiedSet:
    """The :class:`CertifiedSet` of a controller and its certificate's inputs.

    Args:
        controller: the backstepping controller.
        error_bounds: per subsystem ``ē_i`` (``None`` where ``f_i`` is known).
        lipschitz: the ``L_{ψ_j ξ_k}`` table of the certificate.
        v_hat: ``υ̂_0`` ``(n,)``.
        input_deviation: ``Δ``: the set holds for every input within ``Δ`` of ``υ̂_0``.
        region: the terminal ball (default: computed, :func:`~isps_torch.certify.region.certified_region`).
        settings: :class:`TubeSettings`.

    Returns:
        The :class:`CertifiedSet`.
    """
    return CertifiedSet(
        controller,
        error_bounds=error_bounds,
        lipschitz=lipschitz,
        v_hat=v_hat,
        input_deviation=input_deviation,
        region=region,
        settings=settings,
    )


def certify_states(
    controller: BacksteppingController,
    x0: Tensor,
    *,
    error_bounds: Sequence[float | None],
    lipschitz: LipschitzLike,
    v_hat: Tensor | Sequence[float] | float,
    input_deviation: float = 0.0,
    region: CertifiedRegion | None = None,
    settings: TubeSettings | None = None,
    progress: bool = False,
) -> StateCertificate:
    """Certify each initial state of ``x0`` ``(S, d)`` by its tube (module docstring).

    Args:
        controller: the backstepping controller.
        x0: ``(S, d)`` initial states.
        error_bounds: per subsystem ``ē_i`` (``None`` where ``f_i`` is known).
        lipschitz: the ``L_{ψ_j ξ_k}`` table of the certificate.
        v_hat: ``υ̂_0`` ``(n,)``.
        input_deviation: ``Δ``: the states are certified for every input within ``Δ`` of ``υ̂_0``.
        region: the terminal ball (default: computed, :func:`~isps_torch.certify.region.certified_region`).
        settings: :class:`TubeSettings`.
        progress: a progress bar.

    Returns:
        A :class:`StateCertificate` with per-state ``certified``, ``margin``, ``terminal_time``, ``reason``.
    """
    cs = certified_set(
        controller,
        error_bounds=error_bounds,
        lipschitz=lipschitz,
        v_hat=v_hat,
        input_deviation=input_deviation,
        region=region,
        settings=settings,
    )
    return cs.certify(x0, progress=progress)


def _merged(cert: StateCertificate, part: StateCertificate, rows: Tensor) -> StateCertificate:
    """``cert`` with the rows ``rows`` replaced by ``part``'s (certified by a local box)."""
    out = {}
    for name in ("certified", "margin", "terminal_time", "reason_code", "steps"):
        v = getattr(cert, name).clone()
        v[rows] = getattr(part, name).to(v.device)
        out[name] = v
    return StateCertificate(
        states=cert.states, why_none=cert.why_none, seconds=cert.seconds + part.seconds, **out
    )
