site_name: pendax
site_description: Differentiable JAX simulator for the dynamics and control of n-body planar pendulums
docs_dir: docs
site_dir: site
strict: true
validation:
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    - scheme: default
      primary: white
      accent: amber

# hooks.py: the generated parts (CLI reference, API pages, benchmark tables and figures,
# the notebooks executed at small sizes); docs/hooks.py says how
hooks:
  - docs/hooks.py

exclude_docs: |
  hooks.py
  __pycache__/

not_in_nav: |
  notebooks/README.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.details

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocs-jupyter:
      include: ["notebooks/*.ipynb"]
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: null
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            show_bases: true
            heading_level: 3
            filters: ["!^_"]
            merge_init_into_class: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The paper in code: paper-map.md
  - User guide:
      - The model: model.md
      - Control and the singular manifold: control.md
      - The uncertain system: uncertain.md
      - Sweeps: sweeps.md
      - Tuning: tuning.md
      - Long chains: long-chains.md
  - "pendax.solvers: stiff solvers for diffrax": solvers.md
  - Notebooks:
      - Case (i), nominal: notebooks/01_case_i_nominal.ipynb
      - The uncertain system: notebooks/02_uncertain_system.ipynb
      - Tuning: notebooks/03_tuning.ipynb
      - Sweeps: notebooks/04_sweeps.ipynb
      - A pendulum of one's own: notebooks/05_own_pendulum.ipynb
  - Reference:
      - pendax: api/pendax.md
      - pendax.solvers: api/solvers.md
      - pendax.plots: api/plots.md
      - Command line: cli.md
  - Benchmarks: benchmarks.md
  - Notes on the paper: paper-notes.md
  - Development: development.md
