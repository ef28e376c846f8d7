site_name: milpreach
site_description: Exact (MILP) and relaxed (CROWN) reachability and robust MPC for neural network dynamic models
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

# Broken links, missing anchors and pages left out of the nav fail the strict build.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

# Files under docs/ that are not pages of the site.
exclude_docs: |
  _*.py

hooks:
  - docs/_hooks.py

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.snippets:
      base_path: [docs]
      check_paths: true

extra_css:
  - assets/extra.css

extra_javascript:
  - assets/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            extensions:
              - docs/_griffe_rst.py
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            filters: public
            heading_level: 2
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_if_no_docstring: true

nav:
  - Home: index.md
  - Install: install.md
  - User guide:
      - Networks and NNDMs: guide/networks.md
      - Sets: guide/sets.md
      - Relaxed bounds: guide/bounds.md
      - Exact encodings and solvers: guide/exact.md
      - Robust MPC formulations: guide/mpc.md
      - Cross-validation: guide/cross-validation.md
      - Experiments and sweeps: guide/experiments.md
      - CLI: guide/cli.md
  - Tutorials:
      - tutorials/index.md
      - 1. Bound a torch model: tutorials/01_bound_a_torch_model.md
      - 2. NNDM reachability: tutorials/02_nndm_reachability.md
      - 3. One robust MPC step: tutorials/03_robust_mpc_step.md
      - 4. Bring your own model: tutorials/04_bring_your_own_model.md
      - 5. Reproduce the paper: tutorials/05_reproduce_the_paper.md
      - 6. Verify a downloaded network: tutorials/06_verify_a_downloaded_network.md
  - API reference:
      - reference/index.md
      - milpreach.core: reference/core.md
      - milpreach.bounds: reference/bounds.md
      - milpreach.milp: reference/milp.md
      - milpreach.solvers: reference/solvers.md
      - milpreach.encoders: reference/encoders.md
      - milpreach.analysis: reference/analysis.md
      - milpreach.control: reference/control.md
      - milpreach.systems: reference/systems.md
      - milpreach.experiments: reference/experiments.md
      - milpreach.cli: reference/cli.md
  - Benchmarks: benchmarks.md
