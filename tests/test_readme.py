"""The README's Python example runs as written, and its quick-start commands match .ci/run."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_quick_start_test_command_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"## Quick start\s+```bash\n(.*?)```", readme, re.S).group(1).strip().splitlines()
    assert len(block) == 2 and "isps-torch run configs/maglev_auto.yaml" in block[0]
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()
    assert ci[-1] == block[1], "the last line of .ci/run must be the README's test command"


@pytest.mark.slow
def test_readme_python_example_runs():
    readme = (ROOT / "README.md").read_text()
    code = re.search(r"#+ From Python\s+```python\n(.*?)```", readme, re.S).group(1)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)  # noqa: S102 - our own documentation
    ctrl, plant, auto = scope["ctrl"], scope["plant"], scope["auto"]
    assert auto.check.ok
    x = plant.sample_uniform(5)
    assert ctrl(x, 0.0).shape == (5, 1)


def test_certified_set_table_is_the_benchmarks_data():
    """The README's certified-set table is ``benchmarks/bench_certified_set.py``'s rendering of its JSON (the
    docs' benchmark page renders the same file at build time): no number pasted by hand."""
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location("bench_cs", ROOT / "benchmarks" / "bench_certified_set.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    data = json.loads((ROOT / "benchmarks" / "results" / "certified_set.json").read_text())
    readme = (ROOT / "README.md").read_text()
    assert bench.table(data["rows"]) in readme
    for row in data["rows"]:  # what would falsify the certified set must never happen (coverage is measured)
        assert row["targets"]["certified_but_left = 0"], row["run"]
        assert row["targets"]["certified pairs: 0 exits, 0 non-finite, 0 tube and 0 corrected violations"], (
            row["run"]
        )
