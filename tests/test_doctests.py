"""The ``Examples:`` sections of the package's docstrings run as doctests (``# doctest: +SKIP`` lines do not).

One test per module of ``isps_torch``, so a failing example names its module. Examples are kept small (seconds
in all): they document a call, they do not benchmark it.
"""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import isps_torch

FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def _modules() -> list[str]:
    names = ["isps_torch"]
    for info in pkgutil.walk_packages(isps_torch.__path__, prefix="isps_torch."):
        if info.name.endswith("__main__"):
            continue  # running it would start the command line
        names.append(info.name)
    return sorted(names)


def _with_examples(name: str) -> bool:
    mod = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    return any(t.examples for t in finder.find(mod, name))


MODULES = _modules()

# Examples in files another engineer owns right now; each is an expected failure (strict: when it is fixed the
# XPASS fails and the entry must go), not an exemption.
PENDING: dict[str, str] = {}


def test_some_modules_have_examples():
    # the discovery above must not silently find nothing
    assert sum(_with_examples(m) for m in MODULES) >= 10


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(m, marks=pytest.mark.xfail(reason=PENDING[m], strict=True)) if m in PENDING else m
        for m in MODULES
    ],
)
def test_module_doctests(name):
    mod = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    tests = [t for t in finder.find(mod, name) if t.examples]
    if not tests:
        pytest.skip("no examples")
    out: list[str] = []
    for t in tests:
        runner.run(t, out=out.append)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, "".join(out)
