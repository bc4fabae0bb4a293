"""One symbol per quantity (issue 22): ``b_i`` are the couplings of the strict-feedback chain, the model-error
bounds are ``ē_i`` (``e_bar_i`` in ASCII), in the docs, the README, the docstrings and the messages alike."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Phrases that use ``b`` for an error bound (what the pages and messages once said).
ERROR_BOUND_AS_B = re.compile(
    r"error bounds? `?b_|W_i = b_i|\bb_i = (?:η|eta|‖|\|\|)|(?:≤|<=) b_[0-9i]\b|\(`b = |`b = 0\.\d|b_i = \\eta|``b_i`` from the Monte Carlo|for that ``b_i``"
)


def _files() -> list[Path]:
    pages = [ROOT / "README.md", *(ROOT / "docs").rglob("*.md")]
    code = [
        *(ROOT / "isps_torch").rglob("*.py"),
        *(ROOT / "benchmarks").glob("*.py"),
        *(ROOT / "docs").rglob("*.py"),
    ]
    return [p for p in pages + code if "generated" not in p.parts]


def test_error_bounds_are_never_called_b():
    hits = [
        f"{p.relative_to(ROOT)}:{i}: {line.strip()[:120]}"
        for p in _files()
        for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
        if ERROR_BOUND_AS_B.search(line)
    ]
    assert not hits, "the error bounds are ē_i (e_bar_i), b_i the couplings:\n" + "\n".join(hits)


def test_the_pattern_catches_the_old_phrases():
    for old in (
        "the error bounds `b_i`",
        "W_i = b_i + ...",
        "(`b = 0.275`)",
        "P(||f_i - mu_i|| <= b_i on X)",
    ):
        assert ERROR_BOUND_AS_B.search(old), old
    for ok in ("ξ̇_i = f_i(ν_i) + b_i ξ_{i+1}", "M_{i,i±1} = |b_i|", "ē_i = ‖η_i‖‖ρ̄_i‖"):
        assert not ERROR_BOUND_AS_B.search(ok), ok
