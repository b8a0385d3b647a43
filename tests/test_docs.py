"""The documentation: the site builds with `--strict` (executing the notebooks at small sizes),
its reference covers every public name, its generated parts follow the code and the results
files, and the README stays a short page whose links resolve."""

import argparse
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("pendax_docs_hooks", ROOT / "docs" / "hooks.py")
hooks = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(hooks)
H = hooks.H

# one worker builds the site once for the module (`make test` uses --dist loadgroup)
pytestmark = pytest.mark.xdist_group("docs")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    r = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
         "-d", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-8000:]
    return out


def _ids(html: Path) -> set[str]:
    return set(re.findall(r'id="([^"]+)"', html.read_text()))


# the build executes the four notebooks (side by side, one kernel each): minutes, more when the
# cores are busy, so these two tests (which share it) get more than the suite's 900 s
@pytest.mark.slow
@pytest.mark.timeout(2400)
@pytest.mark.parametrize("module", ["pendax", "pendax.solvers", "pendax.plots"])
def test_the_reference_documents_every_public_name(site, module):
    page = {"pendax": "pendax", "pendax.solvers": "solvers", "pendax.plots": "plots"}[module]
    ids = _ids(site / "api" / page / "index.html")
    names = hooks.public_names(module)
    assert len(names) > 5
    missing = [n for n in names if f"{module}.{n}" not in ids]
    assert not missing, missing


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_the_site_renders_executed_notebooks_math_and_every_cli_option(site):
    for nb in sorted(hooks.NOTEBOOKS.glob("*.ipynb")):
        html = (site / "notebooks" / nb.stem / "index.html").read_text()
        assert "jp-OutputArea-output" in html, nb.name  # executed: cells have outputs
        assert "Traceback" not in html, nb.name
    api = (site / "api" / "pendax" / "index.html").read_text()
    assert 'class="arithmatex"' in api  # the docstrings' LaTeX goes to MathJax
    cli = (site / "cli" / "index.html").read_text()
    ap = hooks.build_parser()
    subs = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    for name, sub in subs.choices.items():
        assert f"pendax {name}" in cli
        for action in sub._actions:
            for opt in action.option_strings:
                assert opt in cli, (name, opt)
    bench = (site / "benchmarks" / "index.html").read_text()
    assert "samples/s" in bench and "[[bench" not in bench


def test_benchmark_tables_in_the_readme_are_the_results_files():
    text = H.README.read_text()
    region = text.split(H.BEGIN, 1)[1].split(H.END, 1)[0].strip()
    assert region == H.tables_markdown(H.load_results(quick=False)).strip(), (
        "benchmarks/README.md's tables differ from benchmarks/results/*.json: rerun the "
        "benchmark, or regenerate them with benchmarks._harness.regenerate_readme()"
    )


def test_the_readmes_throughput_is_the_sweep_benchmarks():
    """The top-level README's sweep throughput is benchmark `sweep`'s figure, as written by
    `python -m benchmarks` (its date, commit, machine and jaxlib with it)."""
    text = (ROOT / "README.md").read_text()
    region = text.split(H.THROUGHPUT[0], 1)[1].split(H.THROUGHPUT[1], 1)[0].strip()
    results = H.load_results(quick=False)
    assert region == H.throughput_line(results)
    assert any(r["figure"] == H.THROUGHPUT_FIGURE for r in results["sweep"]), region


def test_a_figure_quoted_in_prose_comes_from_the_results_with_its_date_and_commit():
    results = H.load_results(quick=False)
    rec = results["nominal"][0]
    md = f"x [[bench nominal | {rec['figure']}]] y"
    out = hooks._BENCH.sub(lambda m: hooks._bench(results, m, "t.md"), md)
    assert H.fmt(rec["value"], rec["unit"]) in out
    assert rec["date"][:10] in out and rec["versions"]["pendax"] in out
    with pytest.raises(ValueError, match="matches 0 records"):
        hooks._BENCH.sub(lambda m: hooks._bench(results, m, "t.md"), "[[bench nominal | nope]]")
    # a record's other entries (dotted), its provenance alone, and bare table cells, which need
    # every record of their file from one run (their caption states it once)
    one = {"figure": "a | b", "value": 3, "unit": "steps", "ratio": None, "baseline_value": None,
           "stats": {"steps": 12}, "date": "2026-01-02T00:00:00", "versions": {"pendax": "x1"}}  # fmt: skip
    other = {**one, "figure": "c", "date": "2026-01-03T00:00:00", "versions": {"pendax": "x2"}}

    def sub(md, res):
        return hooks._BENCH.sub(lambda m: hooks._bench(res, m, "t.md"), md)

    assert sub(r"[[bench k | a \| b | stats.steps | bare]]", {"k": [one]}) == "12"
    assert sub(r"[[bench k | a \| b | when]]", {"k": [one]}) == "measured 2026-01-02, pendax x1"
    assert "2026-01-02" in sub(r"[[bench k | a \| b | stats.steps]]", {"k": [one]})
    with pytest.raises(ValueError, match="from one run"):
        sub(r"[[bench k | a \| b | bare]]", {"k": [one, other]})
    with pytest.raises(ValueError, match="no 'nope'"):
        sub(r"[[bench k | a \| b | nope]]", {"k": [one]})
    # every token in the docs sources names a record that exists
    for page in (ROOT / "docs").rglob("*.md"):
        for m in hooks._BENCH.finditer(page.read_text()):
            hooks._bench(results, m, str(page))


def test_every_pendax_module_is_in_the_layout_with_its_docstring():
    layout = hooks._layout()
    for path in (ROOT / "pendax").rglob("*.py"):
        assert f"`{path.relative_to(ROOT)}`" in layout
    assert "O(n) dynamics of the n-body chain" in layout


def test_the_readme_is_a_short_page_whose_links_resolve():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    local = [u for u in links if "://" not in u]
    assert local, "the README links into the docs"
    for u in local:
        assert (ROOT / u).exists(), u
    for cmd in ("make reproduce", "make test"):
        assert cmd in text
