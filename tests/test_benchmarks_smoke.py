"""Smoke test of the benchmark harness: `python -m benchmarks --quick --only kernel` in a
subprocess writes valid JSON records with the required keys (and leaves README.md alone)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `pytest` (not `python -m pytest`) does not add the root
    sys.path.insert(0, str(ROOT))

pytestmark = [
    pytest.mark.skipif(
        importlib.util.find_spec("scipy") is None,
        reason="scipy is not installed: the benchmark baselines need it (pip install '.[bench]')",
    ),
    pytest.mark.slow,
]


def test_quick_kernel_writes_json(tmp_path):
    from benchmarks._harness import REQUIRED_KEYS

    out = tmp_path / "kernel.json"
    readme = ROOT / "benchmarks" / "README.md"
    before = readme.read_text() if readme.exists() else None
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks", "--quick", "--only", "kernel", "--results", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    recs = json.loads(out.read_text())
    assert isinstance(recs, list) and recs
    for r in recs:
        missing = [k for k in REQUIRED_KEYS if k not in r]
        assert not missing, (r.get("figure"), missing)
        assert r["quick"] is True and r["benchmark"] == "kernel"
        assert {"cpu", "cores", "memory_gib"} <= set(r["machine"])
        assert {"python", "jax", "diffrax", "equinox", "numpy", "scipy"} <= set(r["versions"])
    figs = {r["figure"] for r in recs}
    assert any(f.startswith("closed-loop RHS vmapped, batch 1024") for f in figs), figs
    assert any(f.startswith("compile time: RHS Jacobian") for f in figs), figs
    # quick mode never rewrites the committed README tables
    assert (readme.read_text() if readme.exists() else None) == before


def test_readme_table_regeneration(tmp_path):
    from benchmarks import _harness as H

    rec = H.record(
        "nominal",
        "nominal speed-up vs SciPy BDF",
        0.2,
        "s",
        baseline="SciPy BDF",
        baseline_value=8.0,
        ratio=40.0,
        goal="≥ 20×",
        goal_met=True,
        headline=True,
    )
    md = tmp_path / "README.md"
    md.write_text(f"intro\n{H.BEGIN}\nold\n{H.END}\noutro\n")
    assert H.regenerate_readme({"nominal": [rec]}, path=md)
    txt = md.read_text()
    assert "old" not in txt and txt.startswith("intro") and txt.rstrip().endswith("outro")
    assert "40.0×" in txt and "**met**" in txt
