"""mkdocs hooks: the parts of the site that are generated when it is built, never hand-copied.

- `<!-- pendax:api MODULE -->` (MODULE: `pendax`, `pendax.solvers`, `pendax.plots`) becomes one
  mkdocstrings entry for every public name of the module: for `pendax`, every name
  `pendax/__init__.py` re-exports, grouped by the module that defines it; for the others, their
  `__all__`.
- `<!-- pendax:cli -->` becomes the help of `pendax` and of each subcommand, from the argparse
  parser the command runs (`pendax._cli.build_parser`).
- `<!-- pendax:benchmark-tables -->` becomes the tables of `benchmarks/results/*.json`, the same
  text `python -m benchmarks` writes into `benchmarks/README.md` (`benchmarks._harness`).
- `<!-- pendax:benchmarks-readme -->` becomes `benchmarks/README.md` (less its title) with those
  tables in place of the ones between its markers.
- `[[bench KEY | FIGURE]]` in prose becomes that figure's value from `benchmarks/results/KEY.json`
  with the date and commit of the run (`[[bench KEY | FIGURE | ratio]]`: its ratio;
  `| baseline_value`: its baseline's value; `| FIELD`: any other entry of the record, dotted
  for a nested one, `| stats.steps`; `| when`: the date and commit alone). `| bare` (last)
  leaves out the date and commit, for a table's cells whose caption states them once: it
  fails the build unless every record of KEY.json comes from one run. A figure (`\\|` for a
  `|` in it) or field that is not in the results fails the build.
- `<!-- pendax:layout -->` becomes the list of pendax's modules with the first paragraph of
  each module's docstring.
- Before the build, the notebooks of `notebooks/` are executed at the suite's small sizes
  (`NOTEBOOK_SIZES`; the environment overrides them) into `docs/notebooks/`, which
  mkdocs-jupyter renders with their outputs. `PENDAX_DOCS_EXECUTE=0` copies them unexecuted
  (`make docs-serve`). A notebook that raises fails the build.
"""

from __future__ import annotations

import argparse
import ast
import asyncio
import os
import re
import sys
from pathlib import Path

import nbformat
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks import _harness as H  # noqa: E402
from pendax import plots, solvers  # noqa: E402
from pendax._cli import build_parser  # noqa: E402

NOTEBOOKS = ROOT / "notebooks"
BUILT_NOTEBOOKS = ROOT / "docs" / "notebooks"
#: the notebooks' sizes in the suite and in the docs build (same code path, smaller problems)
NOTEBOOK_SIZES = {"PENDAX_NOTEBOOK_T1": "3.0", "PENDAX_NOTEBOOK_SAMPLES": "16"}

#: the headings of the API reference of `pendax`, by the private module a name comes from
API_GROUPS = {
    "_bodies": "Bodies (Fig. 1, Fig. 2)",
    "_pendulum": "The pendulum",
    "_dynamics": "Equations of motion (Sect. 2)",
    "_chain": "The O(n) chain route",
    "_damping": "Damping (Remark 3)",
    "_equilibrium": "Static equilibrium",
    "_lyapunov": "Lyapunov functions (Eqs. 30-35)",
    "_control": "Controllers (Eqs. 34, 36, 38-44)",
    "_closed_loop": "Closed loops as vector fields",
    "_simulate": "Simulation",
    "_paper": "The paper's cases",
    "_robust": "Robustness (Eq. 53)",
    "_uncertainty": "Uncertainty models",
    "_sweeps": "Monte-Carlo sweeps",
    "_gains": "Gains",
    "_objectives": "Objectives",
    "_tuning": "Tuning",
    "_report": "Tuning reports",
    "_solver": "Solvers (also in pendax.solvers)",
    "_cache": "Compilation cache",
}


def pendax_exports() -> dict[str, list[str]]:
    """The names `pendax/__init__.py` re-exports (`from .m import x as x`), by module `m`."""
    tree = ast.parse((ROOT / "pendax" / "__init__.py").read_text())
    groups: dict[str, list[str]] = {}
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
            for a in node.names:
                if a.asname == a.name and not a.name.startswith("_"):
                    groups.setdefault("_" + node.module.lstrip("_"), []).append(a.name)
    return groups


def public_names(module: str) -> list[str]:
    """Every public name the reference of `module` documents."""
    if module == "pendax":
        return [n for names in pendax_exports().values() for n in names if n != "solvers"]
    return list({"pendax.solvers": solvers, "pendax.plots": plots}[module].__all__)


def _api(module: str) -> str:
    out = [
        f"::: {module}",
        "    options:",
        "      members: false",
        "      show_root_heading: false",
    ]
    if module == "pendax":
        for mod, names in pendax_exports().items():
            names = [n for n in names if n != "solvers"]
            if names:
                out += ["", f"## {API_GROUPS.get(mod, mod.lstrip('_').replace('_', ' '))}"]
                out += [f"\n::: pendax.{n}" for n in names]
    else:
        out += [f"\n::: {module}.{n}" for n in public_names(module)]
    return "\n".join(out) + "\n"


def _cli() -> str:
    ap = build_parser()
    out = ["## pendax", "", "```text", ap.format_help().rstrip(), "```"]
    for action in ap._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += ["", f"## pendax {name}", "", "```text", sub.format_help().rstrip(), "```"]
    return "\n".join(out) + "\n"


def _layout() -> str:
    out = []
    for path in sorted((ROOT / "pendax").rglob("*.py")):
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        first = " ".join(doc.split("\n\n")[0].split())
        out.append(f"- `{path.relative_to(ROOT)}`: {first}")
    return "\n".join(out) + "\n"


_BENCH = re.compile(
    r"\[\[bench\s+([a-z_]+)\s*\|\s*((?:[^|\]\\]|\\\|)+?)\s*"
    r"(?:\|\s*([A-Za-z_][\w.]*)\s*)?(?:\|\s*([A-Za-z_][\w.]*)\s*)?\]\]"
)


def _field(r: dict, path: str):
    """`r`'s entry at the dotted `path` (`stats.steps`), or KeyError."""
    x = r
    for part in path.split("."):
        if not isinstance(x, dict) or part not in x:
            raise KeyError(path)
        x = x[part]
    return x


def _provenance(r: dict) -> str:
    return f"measured {r['date'][:10]}, pendax {r['versions'].get('pendax', '')}"


def _bench(results: dict, m: re.Match, where: str) -> str:
    key, figure = m.group(1), m.group(2).replace("\\|", "|")
    mods = [g for g in (m.group(3), m.group(4)) if g]
    bare = "bare" in mods
    fields = [g for g in mods if g != "bare"]
    token = f"[[bench {key} | {figure}{''.join(' | ' + g for g in mods)}]]"
    if len(fields) > 1 or mods.count("bare") > 1:
        raise ValueError(f"{where}: {token}: at most one field and one 'bare'")
    field = fields[0] if fields else "value"
    records = results.get(key, [])
    hits = [r for r in records if r["figure"] == figure]
    if len(hits) != 1:
        raise ValueError(
            f"{where}: {token} matches {len(hits)} records of "
            f"benchmarks/results/{key}.json (figures there: {[r['figure'] for r in records]})"
        )
    r = hits[0]
    if field == "when":
        return _provenance(r)
    if field == "ratio":
        text = H.fmt_ratio(r["ratio"])
    else:  # the figure's value, its baseline's, or another entry of its record
        try:
            x = _field(r, field)
        except KeyError:
            raise ValueError(f"{where}: {token}: the record has no {field!r}") from None
        if isinstance(x, (dict, list)):
            raise ValueError(f"{where}: {token}: {field!r} is not a number")
        text = H.fmt(x, r["unit"])
    if bare:  # a table's cells: the provenance is stated once, so it must be one run's
        runs = {_provenance(q) for q in records}
        if len(runs) != 1:
            raise ValueError(
                f"{where}: {token}: 'bare' needs every record of {key}.json from one run "
                f"(found {sorted(runs)})"
            )
        return text
    return f"{text} <small>({_provenance(r)})</small>"


#: notebooks executed at once: one per core at most, so that a cell's time is its own compute
#: (five kernels on two cores, beside the suite's other worker, tripled it past the timeout)
#: and the kernels' compilations do not pile up in memory
PARALLEL_NOTEBOOKS = max(1, min(2, os.cpu_count() or 1))


async def _execute(notebooks: list) -> None:
    """Execute the notebooks, `PARALLEL_NOTEBOOKS` kernels at a time (they are independent)."""
    gate = asyncio.Semaphore(PARALLEL_NOTEBOOKS)

    async def one(nb):
        client = NotebookClient(
            nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}
        )
        async with gate:
            await client.async_execute()

    await asyncio.gather(*(one(nb) for nb in notebooks))


def on_pre_build(config, **kwargs):
    BUILT_NOTEBOOKS.mkdir(exist_ok=True)
    execute = os.environ.get("PENDAX_DOCS_EXECUTE", "1") != "0"
    sources = sorted(NOTEBOOKS.glob("*.ipynb"))
    todo = [p for p in sources if execute or not (BUILT_NOTEBOOKS / p.name).exists()]
    notebooks = [nbformat.read(p, as_version=4) for p in todo]
    if execute:
        saved = dict(os.environ)
        os.environ.update({k: os.environ.get(k, v) for k, v in NOTEBOOK_SIZES.items()})
        os.environ["MPLBACKEND"] = "Agg"
        try:
            asyncio.run(_execute(notebooks))
        finally:
            os.environ.clear()
            os.environ.update(saved)
    for path, nb in zip(todo, notebooks, strict=True):
        nbformat.write(nb, BUILT_NOTEBOOKS / path.name)


def on_page_markdown(markdown, page, config, files, **kwargs):
    markdown = markdown.replace("<!-- pendax:cli -->", _cli())
    markdown = markdown.replace("<!-- pendax:layout -->", _layout())
    markdown = re.sub(r"<!-- pendax:api ([a-z.]+) -->", lambda m: _api(m.group(1)), markdown)
    if "<!-- pendax:benchmark" in markdown or "[[bench" in markdown:
        results = H.load_results(quick=False)
        if "<!-- pendax:benchmarks-readme -->" in markdown:
            text = H.README.read_text().split("\n", 1)[1]
            head, rest = text.split(H.BEGIN, 1)
            tail = rest.split(H.END, 1)[1]
            text = head + H.tables_markdown(results) + tail
            markdown = markdown.replace("<!-- pendax:benchmarks-readme -->", text)
        markdown = markdown.replace("<!-- pendax:benchmark-tables -->", H.tables_markdown(results))
        markdown = _BENCH.sub(lambda m: _bench(results, m, page.file.src_path), markdown)
        if "[[bench" in markdown:
            raise ValueError(f"{page.file.src_path}: a [[bench ...]] that does not parse")
    return markdown
