"""Trajectory pairs ``(x, x')`` with their inputs ``(v_hat, v_hat')`` for the δ-ISpS check
(Concepts: simulation).

Three sampled families, and the config's explicit pairs:

* ``"uniform"``: ``x`` and ``x'`` independent and uniform in the box ``X``; ``v_hat' = v_hat``.
* ``"near"``: ``x`` uniform in ``X``, ``x' = x + delta`` with ``||delta||_2`` log-uniform over
  ``near_scale`` (fractions of the box diagonal) in a uniformly random direction; ``v_hat' = v_hat``.
  ``x'`` is kept in ``X`` without clamping coordinates: a coordinate of ``delta`` that would leave the box
  is reflected (which keeps ``||delta||``); if ``x'`` is still outside, ``delta`` is shrunk toward ``x`` to
  the box boundary. The norms actually used are :attr:`PairSet.state_distance`.
* ``"input"``: ``x`` uniform, ``x' = x`` (or a near pair, ``input_state="near"``), and
  ``v_hat' = v_hat + Delta`` with ``||Delta||_2`` log-uniform over ``input_scale`` (absolute units) in a
  random direction.
* ``"config"``: the config's list of ``[x, x']`` (:func:`config_pairs`).

Three more families sample the certified invariant region ``R = {x : ||phi(x) - zeta*|| <= r}``
(Theory: certified region)
(:class:`~isps_torch.certify.region.CertifiedRegion`, given as ``region=``): ``epsilon`` uniform in the ball of radius
``r`` (direction uniform, norm ``r U^{1/d}``), ``x = phi^{-1}(zeta* + epsilon)``:

* ``"region"``: ``x`` and ``x'`` independent in ``R``; ``v_hat' = v_hat``.
* ``"region_near"``: ``epsilon' = epsilon + delta`` with ``||delta||`` log-uniform over ``near_scale`` (fractions
  of the ball's diameter ``2r``), reflected (``epsilon - delta``) or shrunk toward ``epsilon`` to stay in the
  ball; ``v_hat' = v_hat``.
* ``"region_input"``: ``x' = x`` (or a region-near pair, ``input_state="near"``), ``v_hat' = v_hat + Delta``
  with ``||Delta||`` log-uniform over ``input_scale`` capped at the region's ``input_deviation`` (the region
  must have been computed for it).

They are drawn after the families listed before them, from the same generator: adding a region family after
the others never changes the others' draws. Asking for them without a certified region raises
:class:`~isps_torch.certify.region.RegionError` with the reason.

Three more sample the tube-certified set (:class:`~isps_torch.certify.tube.CertifiedSet`, given as
``certified_set=``): states uniform in ``X`` kept when certified (rejection), so both states of every pair are
certified, each with its own input:

* ``"certified"``: ``x`` and ``x'`` independent in the certified set; ``v_hat' = v_hat``.
* ``"certified_near"``: ``x' = x + delta`` as for ``"near"``; a pair whose ``x'`` is not certified is drawn
  again (``x`` and ``delta``).
* ``"certified_input"``: ``x' = x`` (or a certified near pair, ``input_state="near"``) certified for every
  input within ``certified_input_set.input_deviation`` of ``v_hat`` (its own set), and
  ``v_hat' = v_hat + Delta`` with ``||Delta||`` log-uniform over ``input_scale`` capped at
  ``certified_input_deviation``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from ..systems.base import StrictFeedbackSystem
from ..utils.types import DEFAULT_DTYPE

#: The family names, in code order: ``PairSet.family`` holds indices into this tuple.
PAIR_FAMILIES: tuple[str, ...] = (
    "config",
    "uniform",
    "near",
    "input",
    "region",
    "region_near",
    "region_input",
    "certified",
    "certified_near",
    "certified_input",
)
#: The default sampled families (all of ``X``).
SAMPLED_FAMILIES: tuple[str, ...] = ("uniform", "near", "input")
#: The families sampled in the certified invariant region (Theory: certified region); they need ``region=``.
REGION_FAMILIES: tuple[str, ...] = ("region", "region_near", "region_input")
#: The families sampled in the tube-certified set; they need ``certified_set=`` (and ``certified_input_set=``).
CERTIFIED_FAMILIES: tuple[str, ...] = ("certified", "certified_near", "certified_input")


@dataclass(frozen=True, eq=False)
class PairSet:
    """``P`` initial-state pairs with their inputs.

    Attributes:
        x, x_prime: ``(P, d)`` initial states of the two trajectories of each pair.
        v_hat, v_hat_prime: ``(P, n)`` the (constant) external inputs of the two trajectories.
        family: ``(P,)`` int64 codes into :attr:`family_names`.
        family_names: the names the codes refer to (:data:`PAIR_FAMILIES` by default).

    Examples:
        >>> from isps_torch.systems import maglev_system
        >>> g = torch.Generator().manual_seed(0)
        >>> ps = sample_pairs(maglev_system(), count=7, v_hat=torch.tensor([200.0]), generator=g)
        >>> len(ps), ps.family_counts()
        (7, {'uniform': 3, 'near': 2, 'input': 2})
    """

    x: Tensor
    x_prime: Tensor
    v_hat: Tensor
    v_hat_prime: Tensor
    family: Tensor
    family_names: tuple[str, ...] = PAIR_FAMILIES

    def __post_init__(self) -> None:
        for name in ("x", "x_prime", "v_hat", "v_hat_prime", "family"):
            if not isinstance(getattr(self, name), Tensor):
                raise TypeError(
                    f"PairSet.{name} must be a torch.Tensor, got {type(getattr(self, name)).__name__}"
                )
        if self.x.dim() != 2:
            raise ValueError(f"PairSet.x must have shape (P, d), got {tuple(self.x.shape)}")
        P, d = self.x.shape
        if tuple(self.x_prime.shape) != (P, d):
            raise ValueError(
                f"PairSet.x_prime must have shape (P, d) = ({P}, {d}), got {tuple(self.x_prime.shape)}"
            )
        if self.v_hat.dim() != 2 or self.v_hat.shape[0] != P:
            raise ValueError(
                f"PairSet.v_hat must have shape (P, n) with P = {P}, got {tuple(self.v_hat.shape)}"
            )
        if self.v_hat_prime.shape != self.v_hat.shape:
            raise ValueError(
                f"PairSet.v_hat_prime must have shape (P, n) = {tuple(self.v_hat.shape)}, "
                f"got {tuple(self.v_hat_prime.shape)}"
            )
        if tuple(self.family.shape) != (P,) or self.family.dtype != torch.int64:
            raise ValueError(
                f"PairSet.family must be an int64 tensor of shape (P,) = ({P},), "
                f"got {self.family.dtype} {tuple(self.family.shape)}"
            )
        if P and (int(self.family.min()) < 0 or int(self.family.max()) >= len(self.family_names)):
            raise ValueError(f"PairSet.family codes must index family_names {self.family_names}")

    # ---------------------------------------------------------------- views
    def __len__(self) -> int:
        return int(self.x.shape[0])

    @property
    def num_pairs(self) -> int:
        return len(self)

    @property
    def family_labels(self) -> list[str]:
        """The family name of each pair, ``(P,)`` strings."""
        return [self.family_names[c] for c in self.family.tolist()]

    def family_counts(self) -> dict[str, int]:
        """``{name: count}`` for the families present, in :attr:`family_names` order."""
        counts = torch.bincount(self.family.cpu(), minlength=len(self.family_names)).tolist()
        return {name: int(c) for name, c in zip(self.family_names, counts, strict=True) if c}

    def family_mask(self, name: str) -> Tensor:
        """``(P,)`` bool mask of the pairs of family ``name``."""
        if name not in self.family_names:
            raise ValueError(f"unknown pair family {name!r}; expected one of {self.family_names}")
        return self.family == self.family_names.index(name)

    @property
    def state_distance(self) -> Tensor:
        """``(P,)`` ``||x' - x||_2`` (for near pairs the ``||delta||`` actually used)."""
        return torch.linalg.vector_norm(self.x_prime - self.x, dim=-1)

    @property
    def input_distance(self) -> Tensor:
        """``(P,)`` ``||v_hat' - v_hat||_2`` (for input pairs ``||Delta||``)."""
        return torch.linalg.vector_norm(self.v_hat_prime - self.v_hat, dim=-1)

    def subset(self, index: Tensor | Sequence[int] | slice) -> PairSet:
        """The pairs selected by ``index`` (indices, a bool mask or a slice)."""
        if not isinstance(index, slice):
            index = torch.as_tensor(index, device=self.x.device)
        return PairSet(
            x=self.x[index],
            x_prime=self.x_prime[index],
            v_hat=self.v_hat[index],
            v_hat_prime=self.v_hat_prime[index],
            family=self.family[index],
            family_names=self.family_names,
        )

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> PairSet:
        """A copy on ``device`` with floating tensors in ``dtype`` (codes stay int64)."""
        return PairSet(
            x=self.x.to(device=device, dtype=dtype),
            x_prime=self.x_prime.to(device=device, dtype=dtype),
            v_hat=self.v_hat.to(device=device, dtype=dtype),
            v_hat_prime=self.v_hat_prime.to(device=device, dtype=dtype),
            family=self.family.to(device=device),
            family_names=self.family_names,
        )


# -------------------------------------------------------------------------------------------- validation
def _as_vector(v, n: int, name: str, dtype: torch.dtype) -> Tensor:
    v = torch.as_tensor(v, dtype=dtype)
    if v.dim() == 0 and n == 1:
        v = v.reshape(1)
    if tuple(v.shape) != (n,):
        raise ValueError(f"{name} must have shape (n,) = ({n},), got {tuple(v.shape)}")
    if not torch.isfinite(v).all():
        raise ValueError(f"{name} must be finite, got {v.tolist()}")
    return v


def _check_scale(scale, name: str) -> tuple[float, float]:
    try:
        lo, hi = (float(s) for s in scale)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a pair (low, high) of positive numbers, got {scale!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise ValueError(f"{name} must satisfy 0 < low <= high < inf, got ({lo}, {hi})")
    return lo, hi


def _check_count(count, name: str = "count") -> int:
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"{name} must be a positive integer, got {count!r}")
    return count


def split_evenly(count: int, parts: int) -> list[int]:
    """``count`` split into ``parts`` sizes differing by at most one (the first ones larger)."""
    q, r = divmod(count, parts)
    return [q + (1 if i < r else 0) for i in range(parts)]


# -------------------------------------------------------------------------------------------- sampling
def _log_uniform(num: int, scale: tuple[float, float], generator, dtype) -> Tensor:
    lo, hi = math.log10(scale[0]), math.log10(scale[1])
    u = torch.rand(num, generator=generator, dtype=dtype)
    return torch.pow(torch.tensor(10.0, dtype=dtype), lo + (hi - lo) * u)


def _directions(num: int, dim: int, generator, dtype) -> Tensor:
    """``num`` unit vectors uniform on the sphere in ``R^dim``."""
    z = torch.randn(num, dim, generator=generator, dtype=dtype)
    norm = torch.linalg.vector_norm(z, dim=-1, keepdim=True)
    # a zero Gaussian draw has probability 0; fall back to the first axis rather than divide by 0
    e1 = torch.zeros_like(z)
    e1[:, 0] = 1.0
    return torch.where(norm > 0, z / norm.clamp_min(torch.finfo(dtype).tiny), e1)


def place_in_box(x: Tensor, delta: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """``x + delta`` kept in the box ``[lower, upper]`` without clamping coordinates.

    Each coordinate of ``delta`` that would leave the box is reflected (``||delta||`` unchanged); if
    ``x + delta`` is still outside, ``delta`` is shrunk toward ``x`` by the largest factor ``s in (0, 1]``
    with ``x + s delta`` in the box. ``x`` must lie in the box.

    Args:
        x: ``(..., d)`` points in the box.
        delta: ``(..., d)`` offsets.
        lower, upper: ``(d,)`` the box.

    Returns:
        ``x + s delta'`` ``(..., d)`` in the box.
    """
    out = (x + delta < lower) | (x + delta > upper)
    delta = torch.where(out, -delta, delta)
    room = torch.where(delta > 0, upper - x, lower - x)
    safe = torch.where(delta != 0, delta, torch.ones_like(delta))
    ratio = torch.where(delta != 0, room / safe, torch.full_like(delta, math.inf))
    s = ratio.min(dim=-1, keepdim=True).values.clamp(max=1.0)
    xp = x + s * delta
    # only round-off can leave the box after the shrink: clip that, not a real coordinate
    return torch.minimum(torch.maximum(xp, lower), upper)


def _near(system: StrictFeedbackSystem, x: Tensor, scale, generator) -> Tensor:
    lo, hi = system.box(dtype=x.dtype)
    diag = float(torch.linalg.vector_norm(hi - lo))
    r = _log_uniform(x.shape[0], scale, generator, x.dtype) * diag
    delta = r.unsqueeze(-1) * _directions(x.shape[0], system.d, generator, x.dtype)
    return place_in_box(x, delta, lo, hi)


def _check_families(families: Sequence[str]) -> tuple[str, ...]:
    """``families`` as a tuple: at least one, known, none repeated."""
    families = tuple(families)
    if not families:
        raise ValueError(f"families must name at least one of {SAMPLED_FAMILIES}")
    known = SAMPLED_FAMILIES + REGION_FAMILIES + CERTIFIED_FAMILIES
    bad = [f for f in families if f not in known]
    if bad:
        raise ValueError(f"unknown pair families {bad}; expected a subset of {known}")
    if len(set(families)) != len(families):
        raise ValueError(f"families must not repeat a name, got {families}")
    return families


def _as_generator(generator: torch.Generator | int | None) -> torch.Generator | None:
    """A ``torch.Generator`` for an int seed; a generator or ``None`` as given."""
    if isinstance(generator, int) and not isinstance(generator, bool):
        return torch.Generator().manual_seed(generator)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(
            f"generator must be a torch.Generator, an int seed or None, got {type(generator).__name__}"
        )
    return generator


def _box_block(
    system: StrictFeedbackSystem,
    name: str,
    m: int,
    v: Tensor,
    generator,
    near_scale,
    input_scale,
    input_state,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``m`` pairs ``(x, x', v_hat, v_hat')`` of a family sampled in the box: uniform, near or input."""
    x = system.sample_uniform(m, generator=generator)
    vm = v.expand(m, -1).clone()
    vpm = vm.clone()
    if name == "uniform":
        xp = system.sample_uniform(m, generator=generator)
    elif name == "near":
        xp = _near(system, x, near_scale, generator)
    else:  # input
        xp = _near(system, x, near_scale, generator) if input_state == "near" else x.clone()
        r = _log_uniform(m, input_scale, generator, system.dtype)
        vpm = vm + r.unsqueeze(-1) * _directions(m, system.n, generator, system.dtype)
    return x, xp, vm, vpm


def sample_pairs(
    system: StrictFeedbackSystem,
    *,
    count: int,
    v_hat: Tensor | Sequence[float] | float,
    families: Sequence[str] = SAMPLED_FAMILIES,
    generator: torch.Generator | int | None = None,
    near_scale: tuple[float, float] = (1e-6, 1e-1),
    input_scale: tuple[float, float] = (1e-3, 1e1),
    input_state: Literal["same", "near"] = "same",
    device: torch.device | str | None = None,
    region=None,
    region_input_deviation: float | None = None,
    certified_set=None,
    certified_input_set=None,
    certified_input_deviation: float | None = None,
) -> PairSet:
    """Sample ``count`` pairs in ``X``, split as evenly as possible across ``families``.

    The pairs come in blocks, one per family in the order given (earlier families get the extra pair when
    ``count`` does not divide evenly).

    Args:
        system: gives the box ``X`` and the dimensions ``d``, ``n``.
        count: the number of pairs ``P``.
        v_hat: ``(n,)`` the nominal input ``v_hat`` (both trajectories, except ``v_hat'`` of input pairs).
        families: a subset of ``("uniform", "near", "input", "region", "region_near", "region_input")``.
        generator: a ``torch.Generator`` (or an int seed) for reproducible draws; ``None``: the global RNG.
        near_scale: ``(low, high)`` range of ``||delta||`` for near pairs, as fractions of the box diagonal
            ``||upper - lower||``; the norm is log-uniform over it.
        input_scale: ``(low, high)`` range of ``||Delta||`` for input pairs (absolute), log-uniform.
        input_state: ``"same"`` (``x' = x``) or ``"near"`` (``x'`` as a near pair) for input pairs.
        device: where the returned tensors live (sampling is done on the CPU, so draws do not depend on it).
        region: a certified :class:`~isps_torch.certify.region.CertifiedRegion` with its controller attached (needed by
            the region families, which map points of the ``zeta``-ball by ``phi^{-1}``).
        region_input_deviation: the largest ``||Delta||`` of ``"region_input"`` pairs (default and cap: the
            region's ``input_deviation``).
        certified_set: a :class:`~isps_torch.certify.tube.CertifiedSet` (for ``v_hat``): the ``"certified"`` and
            ``"certified_near"`` families draw from it.
        certified_input_set: the certified set of ``"certified_input"`` pairs: computed for an input deviation
            at least ``certified_input_deviation``.
        certified_input_deviation: the largest ``||Delta||`` of ``"certified_input"`` pairs (default and cap:
            ``certified_input_set.input_deviation``).

    Returns:
        A :class:`PairSet` in float64 (the system's dtype).
    """
    count = _check_count(count)
    families = _check_families(families)
    near_scale = _check_scale(near_scale, "near_scale")
    input_scale = _check_scale(input_scale, "input_scale")
    if input_state not in ("same", "near"):
        raise ValueError(f"input_state must be 'same' or 'near', got {input_state!r}")
    generator = _as_generator(generator)
    v = _as_vector(v_hat, system.n, "v_hat", system.dtype)
    wanted = [f for f in families if f in REGION_FAMILIES]
    if wanted:
        _check_region(region, wanted, system, region_input_deviation)
    tubes = [f for f in families if f in CERTIFIED_FAMILIES]
    if tubes:
        certified_input_deviation = _check_certified(
            tubes, system, certified_set, certified_input_set, certified_input_deviation
        )

    blocks = []
    for name, m in zip(families, split_evenly(count, len(families)), strict=True):
        if m == 0:
            continue
        if name in CERTIFIED_FAMILIES:
            cset = certified_input_set if name == "certified_input" else certified_set
            block = _certified_block(
                cset, name, m, v, generator, system, near_scale, input_scale, input_state,
                certified_input_deviation,
            )  # fmt: skip
        elif name in REGION_FAMILIES:
            block = _region_block(
                region, name, m, v, generator, near_scale, input_scale, input_state, region_input_deviation
            )
        else:
            block = _box_block(system, name, m, v, generator, near_scale, input_scale, input_state)
        blocks.append((*block, torch.full((m,), PAIR_FAMILIES.index(name), dtype=torch.int64)))
    x, xp, vs, vps, codes = (torch.cat(parts) for parts in zip(*blocks, strict=True))
    return PairSet(x=x, x_prime=xp, v_hat=vs, v_hat_prime=vps, family=codes).to(device)


def _check_region(region, wanted, system: StrictFeedbackSystem, deviation: float | None) -> None:
    from ..certify.region import CertifiedRegion, RegionError

    if region is None:
        raise RegionError(
            f"pair families {wanted} sample the certified invariant region: pass region= "
            "(isps_torch.certified_region)"
        )
    if not isinstance(region, CertifiedRegion):
        raise TypeError(f"region must be a CertifiedRegion, got {type(region).__name__}")
    if not region.certified:
        raise RegionError(
            f"pair families {wanted} need a certified region, and there is none: {region.why_none}"
        )
    if region.d != system.d:
        raise ValueError(f"the region has d = {region.d}, the system d = {system.d}")
    if region.controller is None:
        raise RegionError(
            "the region has no controller attached (phi^-1 is needed): region.with_controller(...)"
        )
    if "region_input" in wanted:
        dev = region.input_deviation if deviation is None else float(deviation)
        if not (math.isfinite(dev) and 0 < dev <= region.input_deviation * (1 + 1e-12)):
            raise RegionError(
                f"region_input pairs need 0 < ||Delta|| <= the region's input deviation "
                f"{region.input_deviation:.4g} (compute the region with input_deviation > 0, "
                f"config region.input_deviation); asked for {dev:.4g}"
            )


def _check_certified(tubes, system, cset, cset_input, deviation: float | None) -> float | None:
    """Check the certified sets the ``tubes`` families need; returns the cap on ``||Delta||`` of
    ``certified_input`` pairs."""
    from ..certify.tube import CertifiedSet

    need = {"certified_set": cset} if set(tubes) & {"certified", "certified_near"} else {}
    if "certified_input" in tubes:
        need["certified_input_set"] = cset_input
    for name, value in need.items():
        if value is None:
            raise ValueError(
                f"pair families {tubes} sample the tube-certified set: pass {name}= (isps_torch.CertifiedSet)"
            )
        if not isinstance(value, CertifiedSet):
            raise TypeError(f"{name} must be a CertifiedSet, got {type(value).__name__}")
        if value.d != system.d:
            raise ValueError(f"{name} has d = {value.d}, the system d = {system.d}")
    if "certified_input" not in tubes:
        return None
    cap = cset_input.input_deviation
    dev = cap if deviation is None else float(deviation)
    if not (math.isfinite(dev) and 0 < dev <= cap * (1 + 1e-12)):
        raise ValueError(
            f"certified_input pairs need 0 < ||Delta|| <= the input deviation {cap:.4g} their certified set "
            f"was computed for; asked for {dev:.4g}"
        )
    return dev


def _certified_block(cset, name, m, v, generator, system, near_scale, input_scale, input_state, deviation):
    """One block of ``m`` pairs of the tube-certified set: both states certified (rejection from ``X``)."""
    dtype = v.dtype
    vm = v.expand(m, -1).clone()
    vpm = vm.clone()
    near = name == "certified_near" or (name == "certified_input" and input_state == "near")
    if name == "certified":
        both = cset.sample(2 * m, generator).cpu().to(dtype)
        x, xp = both[:m], both[m:]
    elif near:
        x, xp = _certified_near(cset, m, generator, system, near_scale)
    else:
        x = cset.sample(m, generator).cpu().to(dtype)
        xp = x.clone()
    if name == "certified_input":
        lo, hi = min(input_scale[0], deviation), min(input_scale[1], deviation)
        size = _log_uniform(m, (lo, hi), generator, dtype)
        vpm = vm + size.unsqueeze(-1) * _directions(m, v.shape[0], generator, dtype)
    return x, xp, vm, vpm


def _certified_near(cset, m: int, generator, system, near_scale, rounds: int = 64) -> tuple[Tensor, Tensor]:
    """``m`` near pairs with both states certified: ``x`` from the set, ``x' = x + delta`` as for ``"near"``,
    the pairs whose ``x'`` is not certified drawn again (both states), at most ``rounds`` times."""
    from ..certify.tube import CertifiedSetError

    xs, xps, got = [], [], 0
    for _ in range(rounds):
        k = m - got
        x = cset.sample(k, generator).cpu().to(system.dtype)
        xp = _near(system, x, near_scale, generator)
        keep = cset.contains(xp).cpu()
        xs.append(x[keep])
        xps.append(xp[keep])
        got += int(keep.sum())
        if got == m:
            return torch.cat(xs), torch.cat(xps)
    raise CertifiedSetError(
        f"certified_near: only {got} of {m} near pairs with both states certified after {rounds} rounds"
    )


def _in_ball(eps: Tensor, delta: Tensor, radius: float) -> Tensor:
    """``eps + delta`` kept in the ball of ``radius``: ``eps - delta`` if that is inside, else ``eps + s delta``
    with the largest ``s in [0, 1]`` that stays inside (``eps`` must lie in the ball)."""
    r2 = radius * radius
    plus = eps + delta
    minus = eps - delta
    inside_p = (plus * plus).sum(-1) <= r2
    inside_m = (minus * minus).sum(-1) <= r2
    # ||eps + s delta||^2 = r^2: s = (-b + sqrt(b^2 - a c)) / a with a = |delta|^2, b = eps.delta, c = |eps|^2 - r^2
    a = (delta * delta).sum(-1).clamp_min(torch.finfo(eps.dtype).tiny)
    b = (eps * delta).sum(-1)
    c = ((eps * eps).sum(-1) - r2).clamp(max=0.0)
    s = ((-b + torch.sqrt((b * b - a * c).clamp_min(0.0))) / a).clamp(0.0, 1.0) * (1 - 1e-12)
    shrunk = eps + s.unsqueeze(-1) * delta
    return torch.where(inside_p.unsqueeze(-1), plus, torch.where(inside_m.unsqueeze(-1), minus, shrunk))


def _region_block(region, name, m, v, generator, near_scale, input_scale, input_state, deviation):
    """One block of ``m`` region pairs: ``x = phi^{-1}(zeta* + epsilon)``, ``epsilon`` in the ball."""
    from ..certify.region import ball_points, phi_inverse

    d, r = region.d, float(region.radius)
    dtype = v.dtype
    eps = ball_points(m, d, r, generator)
    vm = v.expand(m, -1).clone()
    vpm = vm.clone()
    if name == "region":
        eps_p = ball_points(m, d, r, generator)
    elif name == "region_near" or (name == "region_input" and input_state == "near"):
        size = _log_uniform(m, near_scale, generator, dtype) * (2 * r)
        eps_p = _in_ball(eps, size.unsqueeze(-1) * _directions(m, d, generator, dtype), r)
    else:
        eps_p = eps.clone()
    if name == "region_input":
        dev = region.input_deviation if deviation is None else float(deviation)
        lo, hi = min(input_scale[0], dev), min(input_scale[1], dev)
        size = _log_uniform(m, (lo, hi), generator, dtype)
        vpm = vm + size.unsqueeze(-1) * _directions(m, v.shape[0], generator, dtype)
    ctrl = region.controller
    zs = torch.tensor(region.zeta_star, dtype=dtype)
    both = torch.cat([eps, eps_p]) + zs
    with torch.no_grad():
        xx = phi_inverse(ctrl, both.to(ctrl.gains.device)).cpu().to(dtype)
    x, xp = xx[:m], xx[m:]
    if name == "region_input" and input_state != "near":
        xp = x.clone()
    return x, xp, vm, vpm


def config_pairs(
    initial_states,
    v_hat: Tensor | Sequence[float] | float,
    *,
    v_hat_prime: Tensor | Sequence[float] | float | None = None,
    system: StrictFeedbackSystem | None = None,
    dtype: torch.dtype = DEFAULT_DTYPE,
    device: torch.device | str | None = None,
) -> PairSet:
    """The config's explicit pairs ``sim.initial_states`` (a list of ``[x, x']``), family ``"config"``.

    Args:
        initial_states: ``(P, 2, d)``: ``[[x_1, x'_1], [x_2, x'_2], ...]``.
        v_hat: ``(n,)`` or ``(P, n)`` input of trajectory ``a``.
        v_hat_prime: the same for trajectory ``b``; defaults to ``v_hat``.
        system: if given, ``d`` and ``n`` are checked against it.
        dtype, device: of the tensors.
    """
    try:
        s = torch.as_tensor(initial_states, dtype=dtype)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(
            f"initial_states must be a list of [x, x'] pairs, shape (P, 2, d); could not read it: {exc}"
        ) from exc
    d = system.d if system is not None else (s.shape[-1] if s.dim() == 3 else -1)
    if s.dim() != 3 or s.shape[1] != 2 or s.shape[0] < 1 or (system is not None and s.shape[2] != d):
        expected = f"(P, 2, {d})" if system is not None else "(P, 2, d)"
        raise ValueError(
            f"initial_states must have shape {expected} (a list of [x, x'] pairs), got {tuple(s.shape)}"
        )
    if not torch.isfinite(s).all():
        raise ValueError("initial_states must be finite")
    P = s.shape[0]

    def per_pair(v, name: str) -> Tensor:
        v = torch.as_tensor(v, dtype=dtype)
        if v.dim() == 0:
            v = v.reshape(1)
        if system is not None and v.shape[-1] != system.n:
            raise ValueError(
                f"{name} must have shape (n,) or (P, n) with n = {system.n}, got {tuple(v.shape)}"
            )
        if v.dim() == 1:
            v = v.expand(P, -1).clone()
        if v.dim() != 2 or v.shape[0] != P:
            raise ValueError(f"{name} must have shape (n,) or (P, n) with P = {P}, got {tuple(v.shape)}")
        return v

    va = per_pair(v_hat, "v_hat")
    vb = va.clone() if v_hat_prime is None else per_pair(v_hat_prime, "v_hat_prime")
    if vb.shape != va.shape:
        raise ValueError(f"v_hat_prime must have the shape of v_hat {tuple(va.shape)}, got {tuple(vb.shape)}")
    return PairSet(
        x=s[:, 0].clone(),
        x_prime=s[:, 1].clone(),
        v_hat=va,
        v_hat_prime=vb,
        family=torch.full((P,), PAIR_FAMILIES.index("config"), dtype=torch.int64),
    ).to(device)


def concat_pairs(pair_sets: Sequence[PairSet]) -> PairSet:
    """Concatenate pair sets in order (e.g. the config's pairs first, then the sampled ones).

    Family codes are re-mapped onto the union of the sets' ``family_names`` (in order of appearance).

    Args:
        pair_sets: the sets, in order.

    Returns:
        One :class:`PairSet`.
    """
    sets = list(pair_sets)
    if not sets:
        raise ValueError("concat_pairs needs at least one PairSet")
    for i, p in enumerate(sets):
        if not isinstance(p, PairSet):
            raise TypeError(f"pair_sets[{i}] must be a PairSet, got {type(p).__name__}")
    d, n = sets[0].x.shape[1], sets[0].v_hat.shape[1]
    for i, p in enumerate(sets[1:], start=1):
        if p.x.shape[1] != d or p.v_hat.shape[1] != n:
            raise ValueError(
                f"pair_sets[{i}] has d = {p.x.shape[1]}, n = {p.v_hat.shape[1]}; "
                f"pair_sets[0] has d = {d}, n = {n}"
            )
    names: list[str] = []
    for p in sets:
        names += [f for f in p.family_names if f not in names]
    codes = []
    for p in sets:
        remap = torch.tensor(
            [names.index(f) for f in p.family_names], dtype=torch.int64, device=p.family.device
        )
        codes.append(remap[p.family])
    dev = sets[0].x.device
    return PairSet(
        x=torch.cat([p.x.to(dev) for p in sets]),
        x_prime=torch.cat([p.x_prime.to(dev) for p in sets]),
        v_hat=torch.cat([p.v_hat.to(dev) for p in sets]),
        v_hat_prime=torch.cat([p.v_hat_prime.to(dev) for p in sets]),
        family=torch.cat([c.to(dev) for c in codes]),
        family_names=tuple(names),
    )


__all__ = [
    "CERTIFIED_FAMILIES",
    "PAIR_FAMILIES",
    "REGION_FAMILIES",
    "SAMPLED_FAMILIES",
    "PairSet",
    "concat_pairs",
    "config_pairs",
    "place_in_box",
    "sample_pairs",
    "split_evenly",
]
