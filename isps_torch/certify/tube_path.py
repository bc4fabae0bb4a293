"""The tube check with model-error bounds along each tube (``docs/theory.md``, "Local model-error bounds", *Along
each tube*).

The check of :class:`~isps_torch.certify.tube_check.TubeCheck` forces the deviation ``δ = ζ - ζ̄`` by the bounds
``W_i`` over all of ``X``. Where the model-error bound holds pointwise (the bounds from data alone:
``|f_ij - μ_ij| ≤ η_ij σ_ij`` at every state) the forcing on one interval ``[t_k, t_k + τ]`` only needs the
bound over that interval's ``x``-enclosure, looked up in an :class:`~isps_torch.certify.error_map.ErrorBoundMap`.
The radii then depend on the path, so each state carries its own: the norm radius ``ρ_k`` and the block radii
``p_k``, advanced by the exact solutions of the comparison systems with the interval's constant forcing ``w_k``:

* ``ρ(t_k + s) = e^{-λs} ρ_k + ω_k (1 - e^{-λs}) / λ`` is monotone in ``s`` (it moves towards ``ω_k / λ``), so its
  sup over the interval is ``max(ρ_k, ρ(t_k + τ))``;
* ``p(t_k + s) = p_k + G(s) (M p_k + w_k)`` with ``G(s) = ∫_0^s e^{Mu} du ≥ 0`` nondecreasing in ``s`` (``M``
  Metzler), so ``p(t_k + s) ≤ p_k + G(τ) max(M p_k + w_k, 0)`` on the interval.

Which forcing: the interval's enclosure with the forcing over ``X``, widened by ``2 atol`` (``E⁺``), gives
``w_k = min(W_X, W(E⁺))``; with it the radii are no larger, so the enclosure the check compares with ``∂X`` lies
in the interior of ``E⁺``. A first-exit argument then shows the trajectory stays in ``E⁺`` on the interval, where
``w_k`` holds. By induction over the intervals the radii bound ``δ`` until the state is in the terminal ball, which
keeps it by its own bound. Every coefficient (``e^{-λτ}``, ``(1 - e^{-λτ})/λ``, ``e^{Mτ}``, ``G(τ)``) is the upper
end of an interval enclosure (the augmented exponential ``exp([[Mτ, τI], [0, 0]])``), and each recursion step is
rounded up, so the computed radii are upper bounds of the exact ones.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..interval import rounding as ir
from .error_map import ErrorBoundMap
from .roundoff import interval_expm
from .tube_check import TubeCheck, _Chunk
from .tube_radii import _strictly_lower

F64 = torch.float64
EPS = torch.finfo(F64).eps

__all__ = ["PathTubeCheck"]


def _step_enclosures(M: Tensor, taus: Tensor) -> tuple[Tensor, Tensor]:
    """Upper bounds ``(e^{Mτ_j}, ∫_0^{τ_j} e^{Ms} ds)`` ``(J, h, h)`` each, entrywise and ``≥ 0``, for a Metzler
    ``M``: the upper end of an interval enclosure of the augmented exponential of ``[[Mτ, τI], [0, 0]]`` with its
    products rounded up (the exponential of a Metzler matrix is nondecreasing in every entry, so rounding the
    entries up bounds it from above)."""
    h = M.shape[0]
    J = taus.numel()
    aug = torch.zeros(J, 2 * h, 2 * h, dtype=F64)
    aug[:, :h, :h] = M.to(F64).unsqueeze(0) * taus.view(-1, 1, 1)
    aug[:, :h, h:] = torch.eye(h, dtype=F64).unsqueeze(0) * taus.view(-1, 1, 1)
    aug = torch.where(aug != 0, ir.up(aug), aug)  # a rounded product, moved up: above the exact one
    hi = interval_expm(aug)[1]
    return hi[:, :h, :h].clamp_min(0.0), hi[:, :h, h:].clamp_min(0.0)


class _PathChunk(_Chunk):
    """A chunk with each state's own radii: ``ρ`` ``(B,)`` and ``p`` ``(B, h)``, and the forcing of the step
    it is about to take."""

    def __init__(self, x0: Tensor, h: int) -> None:
        super().__init__(x0)
        B, dev = x0.shape[0], x0.device
        self.rho = torch.zeros(B, dtype=F64, device=dev)
        self.p = torch.zeros(B, h, dtype=F64, device=dev)
        self.w = torch.zeros(B, h, dtype=F64, device=dev)
        self.omega = torch.zeros(B, dtype=F64, device=dev)

    def advance(self, cs: PathTubeCheck, active: Tensor, go: Tensor, level: Tensor, xbar: Tensor) -> None:
        rows = active[go]
        dev = self.eps.device
        w, om = self.w[rows], self.omega[rows]
        up = 1.0 + cs._round
        self.rho[rows] = (cs._decay.to(dev)[level] * self.rho[rows] + cs._unit.to(dev)[level] * om) * up
        if cs.settings.block_tube:
            em, g = cs._em.to(dev)[level], cs._g.to(dev)[level]
            self.p[rows] = (
                torch.einsum("bij,bj->bi", em, self.p[rows]) + torch.einsum("bij,bj->bi", g, w)
            ) * up
        super().advance(cs, active, go, level, xbar)


class PathTubeCheck(TubeCheck):
    """The tube check with the forcing of each interval from an error map (module docstring).

    Args:
        base: the check over ``X`` whose controller, box, nominal, radii (gains, couplings, Lipschitz recursion,
            step levels), settings, tolerance and terminal ball this one shares.
        error_map: the :class:`~isps_torch.certify.error_map.ErrorBoundMap` of the bounds along the tubes.
        error_bounds: the bounds over ``X`` (``None`` where known): the forcing is never above theirs.
        lipschitz: the ``L_{ψ_j ξ_k}`` table (``h - 1`` rows, finite).
        input_deviation: ``Δ`` (added to the last block's forcing).
    """

    def __init__(
        self,
        base: TubeCheck,
        error_map: ErrorBoundMap,
        error_bounds,
        lipschitz,
        input_deviation: float,
    ) -> None:
        super().__init__(
            base.controller, base.lower, base.upper, base.zeta_star, base.A, base.radii, base.settings,
            radius=base.radius, ball_invariant=base.ball_invariant, why_none=base.why_none,
        )  # fmt: skip
        self._atol = base.atol
        if not isinstance(error_map, ErrorBoundMap):
            raise TypeError(f"error_map must be an ErrorBoundMap, got {type(error_map).__name__}")
        if error_map.d != self.d or error_map.n != self.n:
            raise ValueError(
                f"the error map is over d = {error_map.d}, n = {error_map.n}; the set's d = {self.d}"
            )
        if self.radii.C is None:
            raise ValueError("an infinite Lipschitz constant L_psi: no tube can be mapped back to x")
        h = self.h
        self.error_map = error_map
        self.global_bounds = torch.tensor([0.0 if b is None else float(b) for b in error_bounds], dtype=F64)
        # W = T e_bar: W_i = e_i + sum_{j<i} L_{psi_{i-1} xi_j} e_j
        self._T = torch.eye(h, dtype=F64) + _strictly_lower(lipschitz, h)
        self.input_deviation = float(input_deviation)
        self._round = 4.0 * (h + 4) * EPS  # one rounding-up per recursion step (sums of h + 1 products >= 0)
        self.w_X = self._forcing(self.global_bounds.view(1, h))[0]
        self.omega_X = float(torch.linalg.vector_norm(self.w_X)) * (1 + self._round)
        lam = self.radii.lambda_min
        taus = self.radii.taus
        em1, g1 = _step_enclosures(torch.tensor([[-lam]], dtype=F64), taus)
        self._decay, self._unit = em1[:, 0, 0], g1[:, 0, 0]
        self._em, self._g = _step_enclosures(self.radii.M, taus)
        self._M = self.radii.M.to(F64)
        self._width = float((self.upper - self.lower).max())

    def _forcing(self, ebar: Tensor) -> Tensor:
        """``(..., h)`` the block forcing ``T ē`` (``+ Δ`` in the last block), rounded up."""
        T = self._T.to(ebar.device)
        w = (ebar @ T.T) * (1 + self._round)
        w[..., -1] = (w[..., -1] + self.input_deviation) * (1 + self._round)
        return w

    def _sup_radii(self, rho: Tensor, p: Tensor, w: Tensor, omega: Tensor) -> Tensor:
        """``(B, J, h)`` upper bounds of the block radii over each level's interval from the radii ``(ρ, p)`` at
        its start, with forcing ``w`` ``(B, J, h)`` (or ``(h,)``) and its norm ``omega``."""
        dev = rho.device
        up = 1.0 + self._round
        r_next = (self._decay.to(dev) * rho.unsqueeze(-1) + self._unit.to(dev) * omega) * up  # (B, J)
        r_hat = torch.maximum(rho.unsqueeze(-1), r_next)
        J = self._decay.numel()
        out = r_hat.unsqueeze(-1).expand(rho.shape[0], J, self.h)
        if not self.settings.block_tube:
            return out
        M = self._M.to(dev)
        mp = p @ M.T  # (B, h): the exact entries of M, rounded below by gamma of the magnitudes
        mp = mp + (self.h + 2) * EPS * (p @ M.abs().T)
        q = (mp.unsqueeze(1) + w).clamp_min(0.0) * up  # (B, J, h)
        p_hat = (p.unsqueeze(1) + torch.einsum("jik,bjk->bji", self._g.to(dev), q)) * up
        return torch.minimum(out, p_hat)

    def _certify_chunk(self, x0: Tensor, bar) -> tuple[Tensor, ...]:
        base = _Chunk.start(self, x0)
        ch = _PathChunk(x0, self.h)
        for name in ("code", "margin", "terminal", "room", "eps"):
            setattr(ch, name, getattr(base, name))
        active = ch.undecided()
        if self.radius is None or not self.ball_invariant:
            ch.ball_only(self, active)
            bar.update(ch.size)
            return ch.result()
        bar.update(ch.size - active.numel())
        first = True
        while active.numel():
            xbar = x0[active] if first else self._anchor(ch.eps[active])
            decided, go, level = self._check_anchor(ch, active, xbar)
            decided += ch.probe(self, active[go], xbar[go])
            go &= ch.code[active] < 0
            ch.advance(self, active, go, level[go], xbar)
            over = ch.over_budget(active[go], self.settings.max_steps)
            bar.update(decided + int(over.sum()))
            active = ch.undecided()
            first = False
        return ch.result()

    def _check_anchor(self, ch: _PathChunk, active: Tensor, xbar: Tensor) -> tuple[int, Tensor, Tensor]:
        """:meth:`TubeCheck._check_anchor` with each state's radii and each level's forcing from the map."""
        rtol, atol = self.settings.rtol, self._atol
        e, rho, p = ch.eps[active], ch.rho[active], ch.p[active]
        dev = e.device
        B, n = e.shape[0], self.n
        finite = torch.isfinite(xbar).all(-1)
        x = torch.where(finite.unsqueeze(-1), xbar, torch.zeros_like(xbar))
        clear = self._clearance(x)
        now = (
            torch.minimum(rho.unsqueeze(-1), p)
            if self.settings.block_tube
            else rho.unsqueeze(-1).expand(B, self.h)
        )
        dev_bound = torch.minimum(rho, torch.linalg.vector_norm(now, dim=-1))
        reach = torch.linalg.vector_norm(e, dim=-1) + dev_bound
        term_slack = self.radius - reach * (1 + rtol)
        done = finite & (term_slack >= 0)
        C = self.radii.C.to(dev)
        clear0 = (clear - (now @ C.T) * (1 + rtol) - atol).amin(-1)
        counted = finite & (~done | (ch.steps[active] == 0))
        ch.margin[active] = torch.where(counted, torch.minimum(ch.margin[active], clear0), ch.margin[active])
        drift = self._drift(e, self._taus.to(dev))  # (B, J, h)
        # the enclosure of each level's interval with the forcing over X, widened: where the map is read
        r_X = self._sup_radii(rho, p, self.w_X.to(dev), torch.tensor(self.omega_X, dtype=F64, device=dev))
        # 2 atol and a hair more: strictly wider than the enclosure compared with the faces (atol may be 0)
        gap = 2 * atol + 4 * EPS * self._width
        half = (((r_X + drift) @ C.T) * (1 + rtol) + gap).repeat_interleave(n, dim=-1)  # (B, J, d)
        J = half.shape[1]
        centre = x.unsqueeze(1).expand(B, J, self.d)
        ebar = self.error_map.bounds((centre - half).reshape(-1, self.d), (centre + half).reshape(-1, self.d))
        ebar = torch.minimum(ebar.view(B, J, self.h), self.global_bounds.to(dev))
        w = self._forcing(ebar)
        omega = torch.linalg.vector_norm(w, dim=-1) * (1 + self._round)
        r = self._sup_radii(rho, p, w, omega)
        sig = (r + drift) @ C.T
        slack = (clear.unsqueeze(1) - sig * (1 + rtol) - atol).amin(-1)  # (B, J)
        ok = (slack > 0) & finite.unsqueeze(-1)
        level = torch.argmax(ok.to(torch.int8), dim=-1)
        rows = torch.arange(B, device=dev)
        ch.w[active] = w[rows, level]
        ch.omega[active] = omega[rows, level]
        failed = ~done & ~ok.any(-1)
        ch.decide(active[done], "certified", terminal=ch.t[active][done])
        worst = torch.where(
            finite[failed], torch.minimum(ch.margin[active[failed]], slack[failed, -1]), -math.inf
        )
        ch.decide(active[failed], "tube", margin=worst)
        ch.term_slack[active] = term_slack
        return int(done.sum()) + int(failed.sum()), ~done & ~failed, level
