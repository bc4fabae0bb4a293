"""The delta-ISpS certificate of Theorem 4.1 (with Theorem 2.1 and Remark 4.4), as corrected in
``Theory: Theorem 4.1 in our notation``.

The proof of Theorem 4.1 shows, for ``V = ||phi(x) - phi(x')||^2`` and ``d = sqrt(V)``,

.. math::
    \\dot V \\le -k V + \\|\\hat\\upsilon - \\hat\\upsilon'\\|^2 + \\tilde c,\\qquad k = \\min_i k_i,

    k_1 = 2\\lambda_1 - 2,\\quad k_i = 2\\lambda_i - 2 - 2\\sum_{j<i} L_{\\psi_{i-1}\\xi_j},\\quad
    k_h = 2\\lambda_h - 3 - 2\\sum_{j<h} L_{\\psi_{h-1}\\xi_j}\\quad (h = 1:\\ k_1 = 2\\lambda_1 - 3),

    \\tilde c = 2\\sum_i \\bar e_i^2 + 2\\sum_{i\\ge 2}\\sum_{j<i} L_{\\psi_{i-1}\\xi_j}\\, \\bar e_j^2,
    \\qquad \\bar e_i = \\|\\eta_i\\|\\|\\bar\\rho_i\\| \\ (0 \\text{ where } f_i \\text{ is known}),

which is sound. The comparison lemma then gives the **corrected** bound (the default)

.. math::
    d(t) \\le \\sqrt{e^{-kt} d_0^2 + (\\|\\Delta\\hat\\upsilon\\|_\\infty^2 + \\tilde c)(1 - e^{-kt})/k},
    \\qquad \\beta(r, t) = e^{-kt/2} r,\\ \\gamma(r) = r/\\sqrt k,\\ c = \\sqrt{\\tilde c / k},

whereas the paper's final step (Theorem 2.1's Gronwall step ``V <= e^{-kt}V0 + t e^{-kt} a`` and
``alpha_lower(r) = r`` although ``V = d^2``) prints

.. math::
    d(t) \\le 6 e^{-kt} d_0^2 + \\frac{3\\|\\Delta\\hat\\upsilon\\|_\\infty^2}{e k} + \\frac{3\\tilde c}{e k},

which is not a bound (it is below ``d0`` at ``t = 0`` for ``d0 < 1/6`` once ``c`` is small). Both are offered:
``paper`` to reproduce the figures, ``corrected`` to rely on. When ``k <= 0`` there is no certificate: every
bound and constant is ``+inf`` (never NaN, never negative). The certificate holds with the probability
attached to the error bounds ``ē_i`` used (Remark 4.3), recorded in ``probability`` / ``probability_source``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..control.gains import LipschitzLike, lipschitz_table

__all__ = ["Certificate", "compute_certificate", "decay_rates", "practical_constant"]

ArrayLike = Tensor | float | Sequence[float]


def _json_float(v: float | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class Certificate:
    """A delta-ISpS certificate (or its absence, ``certified = False``).

    Attributes:
        gains: ``(lambda_1, ..., lambda_h)``.
        k_i: the decay rates per stage (may be ``<= 0``).
        k: ``min k_i``.
        c_tilde: the practical constant ``c~`` of ``V' <= -kV + ||dv||^2 + c~``.
        error_bounds: per subsystem ``ē_i = ||eta_i|| ||rho_bar_i||``; ``None`` where ``f_i`` is known.
        lipschitz: the table ``L[j-1][k-1]`` used.
        probability: the lower confidence limit on the probability that the error bounds hold, or ``None``.
        probability_source: which bound that probability belongs to (Remark 4.3).
        certified: ``k > 0`` (and ``c~`` finite): a certificate exists.
        c_paper: ``3 c~ / (e k)`` (paper, as printed); ``+inf`` when not certified.
        c_corrected: ``sqrt(c~ / k)``; ``+inf`` when not certified.
    """

    gains: tuple[float, ...]
    k_i: tuple[float, ...]
    k: float
    c_tilde: float
    error_bounds: tuple[float | None, ...]
    lipschitz: tuple[tuple[float, ...], ...]
    probability: float | None
    probability_source: str
    certified: bool
    c_paper: float
    c_corrected: float

    @property
    def h(self) -> int:
        return len(self.gains)

    # ------------------------------------------------------------------ helpers
    def _tensors(self, *values: ArrayLike) -> list[Tensor]:
        device = next((v.device for v in values if isinstance(v, Tensor)), None)
        out = []
        for v in values:
            t = torch.as_tensor(v, dtype=torch.float64, device=device)
            if torch.isnan(t).any() or (t < 0).any():
                raise ValueError("distances, times and input differences must be non-negative (no NaN)")
            out.append(t)
        return out

    def _curve_inputs(self, d0: ArrayLike, t: ArrayLike, dv_inf: ArrayLike):
        """Validated ``d0``, ``dv`` (broadcast together), ``t`` on the time axis, and the ``(T, P)`` shape."""
        d0, t, dv = self._tensors(d0, t, dv_inf)
        d0, dv = torch.broadcast_tensors(d0, dv)
        tt = self._grid(t, d0)
        return d0, tt, dv, torch.broadcast_shapes(tt.shape, d0.shape)

    @staticmethod
    def _grid(t: Tensor, other: Tensor) -> Tensor:
        """``t`` ``(T,)`` against ``other`` ``(P,)``: ``t`` gets trailing singleton dims -> ``(T, P)``."""
        return t.reshape(t.shape + (1,) * other.dim())

    # ------------------------------------------------------------------ the corrected (default) bound
    def beta_corrected(self, r: ArrayLike, t: ArrayLike) -> Tensor:
        """``beta(r, t) = e^{-kt/2} r``: ``(T, P)`` for ``r`` ``(P,)`` and ``t`` ``(T,)``.

        ``+inf`` if not certified. The corrected bound is at most ``beta(d0, t) + gamma(dv) + c``, as
        ``sqrt(a + b) <= sqrt(a) + sqrt(b)``.
        """
        r, t = self._tensors(r, t)
        tt = self._grid(t, r)
        if not self.certified:
            return torch.full(
                torch.broadcast_shapes(tt.shape, r.shape), math.inf, dtype=torch.float64, device=r.device
            )
        return torch.exp(-0.5 * self.k * tt) * r

    def gamma_corrected(self, r: ArrayLike) -> Tensor:
        """``gamma(r) = r / sqrt(k)``; ``+inf`` if not certified."""
        (r,) = self._tensors(r)
        if not self.certified:
            return torch.full_like(r, math.inf)
        return r / math.sqrt(self.k)

    def bound_corrected(self, d0: ArrayLike, t: ArrayLike, dv_inf: ArrayLike = 0.0) -> Tensor:
        """``sqrt(e^{-kt} d0^2 + (dv^2 + c~)(1 - e^{-kt}) / k)``.

        Args:
            d0: initial closeness ``||phi(x) - phi(x')||`` ``(P,)`` (or any shape).
            t: times ``(T,)``.
            dv_inf: ``||v_hat - v_hat'||_inf``, broadcastable against ``d0``.

        Returns:
            ``(T, P)`` (``t.shape + broadcast(d0, dv_inf).shape``); ``+inf`` everywhere if not certified.
        """
        d0, tt, dv, shape = self._curve_inputs(d0, t, dv_inf)
        if not self.certified:
            return torch.full(shape, math.inf, dtype=torch.float64, device=d0.device)
        decay = torch.exp(-self.k * tt)
        rise = -torch.expm1(-self.k * tt) / self.k  # (1 - e^{-kt}) / k, accurate for small kt
        return torch.sqrt(decay * d0**2 + (dv**2 + self.c_tilde) * rise).expand(shape)

    # ------------------------------------------------------------------ the paper's printed bound
    def beta_paper(self, r: ArrayLike, t: ArrayLike) -> Tensor:
        """The paper's ``beta(r, t) = 6 e^{-kt} r^2`` (``(T, P)``); ``+inf`` if not certified."""
        r, t = self._tensors(r, t)
        tt = self._grid(t, r)
        if not self.certified:
            return torch.full(
                torch.broadcast_shapes(tt.shape, r.shape), math.inf, dtype=torch.float64, device=r.device
            )
        return 6.0 * torch.exp(-self.k * tt) * r**2

    def gamma_paper(self, r: ArrayLike) -> Tensor:
        """The paper's ``gamma(r) = 3 r^2 / (e k)`` (``sigma(r) = r^2``); ``+inf`` if not certified."""
        (r,) = self._tensors(r)
        if not self.certified:
            return torch.full_like(r, math.inf)
        return 3.0 * r**2 / (math.e * self.k)

    def bound_paper(self, d0: ArrayLike, t: ArrayLike, dv_inf: ArrayLike = 0.0) -> Tensor:
        """The paper's printed ``6 e^{-kt} d0^2 + 3 dv^2/(e k) + 3 c~/(e k)`` — NOT a valid bound
        (Theory: Theorem 4.1 in our notation).

        Shapes as :meth:`bound_corrected`; ``+inf`` everywhere if not certified.
        """
        d0, tt, dv, shape = self._curve_inputs(d0, t, dv_inf)
        if not self.certified:
            return torch.full(shape, math.inf, dtype=torch.float64, device=d0.device)
        ek = math.e * self.k
        return (6.0 * torch.exp(-self.k * tt) * d0**2 + 3.0 * dv**2 / ek + 3.0 * self.c_tilde / ek).expand(
            shape
        )

    # ------------------------------------------------------------------ reporting
    def summary(self) -> str:
        if not self.certified:
            worst = min(range(self.h), key=lambda i: self.k_i[i]) + 1
            return (
                f"NOT certified: k = {self.k:.6g} <= 0 (k_{worst} = {self.k_i[worst - 1]:.6g}); "
                "no delta-ISpS certificate, bounds are infinite"
            )
        prob = "" if self.probability is None else f", with probability >= {self.probability:.6g}"
        return (
            f"certified: k = {self.k:.6g}, c~ = {self.c_tilde:.6g}, c (corrected) = {self.c_corrected:.6g}, "
            f"c (paper) = {self.c_paper:.6g}{prob} [{self.probability_source}]"
        )

    def to_dict(self) -> dict:
        """Strict-JSON-safe values: ``+inf`` (no certificate) and NaN become ``None``."""
        return {
            "gains": [_json_float(g) for g in self.gains],
            "k_i": [_json_float(v) for v in self.k_i],
            "k": _json_float(self.k),
            "c_tilde": _json_float(self.c_tilde),
            "error_bounds": [_json_float(b) for b in self.error_bounds],
            "lipschitz": [[_json_float(v) for v in row] for row in self.lipschitz],
            "probability": _json_float(self.probability),
            "probability_source": self.probability_source,
            "certified": self.certified,
            "c_paper": _json_float(self.c_paper),
            "c_corrected": _json_float(self.c_corrected),
        }


def decay_rates(gains: Sequence[float], lipschitz: LipschitzLike) -> tuple[float, ...]:
    """``k_i`` of Theorem 4.1.

    .. math::
        k_1 = 2\\lambda_1 - 2,\\quad k_i = 2\\lambda_i - 2 - 2\\sum_{j<i} L_{\\psi_{i-1}\\xi_j},\\quad
        k_h = 2\\lambda_h - 3 - 2\\sum_{j<h} L_{\\psi_{h-1}\\xi_j};\\qquad h = 1:\\ k_1 = 2\\lambda_1 - 3.
    """
    gains = [float(g) for g in gains]
    h = len(gains)
    table = lipschitz_table(lipschitz, h)
    out = []
    for i, lam in enumerate(gains, start=1):
        base = 3.0 if i == h else 2.0
        s = math.fsum(table[i - 2]) if i >= 2 else 0.0
        out.append(2.0 * lam - base - 2.0 * s)
    return tuple(out)


def practical_constant(lipschitz: LipschitzLike, error_bounds: Sequence[float | None]) -> float:
    """``c~ = 2 sum_i ē_i^2 + 2 sum_{i>=2} sum_{j<i} L_{psi_{i-1} xi_j} ē_j^2`` (``None`` counts as 0)."""
    b = [0.0 if v is None else float(v) for v in error_bounds]
    h = len(b)
    table = lipschitz_table(lipschitz, h)
    if any(math.isnan(v) or v < 0 for v in b):
        raise ValueError(f"error bounds must be non-negative, got {list(error_bounds)}")
    terms = [2.0 * v**2 for v in b]
    for i in range(2, h + 1):
        for j in range(1, i):
            if b[j - 1] > 0:  # a zero error bound contributes nothing, even against an infinite L
                terms.append(2.0 * table[i - 2][j - 1] * b[j - 1] ** 2)
    return math.fsum(terms)


def compute_certificate(
    gains: Sequence[float],
    lipschitz: LipschitzLike,
    error_bounds: Sequence[float | None],
    *,
    probability: float | None = None,
    probability_source: str | None = None,
) -> Certificate:
    """Assemble the :class:`Certificate` of Theorem 4.1 from gains, Lipschitz bounds and model-error bounds.

    Args:
        gains: ``[lambda_1, ..., lambda_h]``.
        lipschitz: a :class:`isps_torch.control.PsiLipschitz` or the table ``L[j-1][k-1]``.
        error_bounds: per subsystem ``ē_i = ||eta_i|| ||rho_bar_i||`` (``0`` or ``None`` where ``f_i`` is
            known or the model is exact).
        probability: the probability (a lower confidence limit) that every ``||f_i - mu_i|| <= ē_i`` on ``X``
            holds; the certificate inherits it (Remark 4.3).
        probability_source: which bound that probability belongs to (e.g. "Monte Carlo, Clopper-Pearson lower
            limit at confidence 1 - 1e-10, M = 10^6"); a default text says what was (not) given.

    Returns:
        The certificate; ``certified`` is ``False`` (bounds ``+inf``) when ``k <= 0``.
    """
    gains = tuple(float(g) for g in gains)
    h = len(gains)
    if h < 1:
        raise ValueError("gains must hold at least lambda_1")
    bounds = tuple(None if b is None else float(b) for b in error_bounds)
    if len(bounds) != h:
        raise ValueError(
            f"error_bounds must hold h = {h} values (None where f_i is known), got {len(bounds)}"
        )
    if probability is not None:
        probability = float(probability)
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"probability must lie in [0, 1], got {probability}")
    table = lipschitz_table(lipschitz, h)
    k_i = decay_rates(gains, table)
    k = min(k_i)
    c_tilde = practical_constant(table, bounds)
    certified = bool(math.isfinite(k) and k > 0 and math.isfinite(c_tilde))
    if certified:
        c_paper = 3.0 * c_tilde / (math.e * k)
        c_corrected = math.sqrt(c_tilde / k)
    else:
        c_paper = c_corrected = math.inf
    if probability_source is None:
        if all(b is None or b == 0.0 for b in bounds):
            probability_source = "no model error (exact or known drifts): deterministic"
        elif probability is None:
            probability_source = (
                "unspecified: no probability was attached to the error bounds (Remark 4.3: the certificate "
                "holds with the probability of the bound used)"
            )
        else:
            probability_source = "given by the caller (source not stated)"
    return Certificate(
        gains=gains,
        k_i=k_i,
        k=k,
        c_tilde=c_tilde,
        error_bounds=bounds,
        lipschitz=tuple(tuple(r) for r in table),
        probability=probability,
        probability_source=str(probability_source),
        certified=certified,
        c_paper=c_paper,
        c_corrected=c_corrected,
    )
