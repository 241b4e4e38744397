site_name: ddscbf-gp
site_description: Data-driven stochastic control barrier functions with Gaussian-process learning of the unknown diffusion
docs_dir: docs
site_dir: _site
use_directory_urls: false
strict: true
exclude_docs: |
  hooks.py
  _shots/
hooks:
  - docs/hooks.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    scheme: default
    primary: indigo

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - autorefs
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            heading_level: 3
            show_if_no_docstring: false
            filters: ["!^_"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - Your system in a file: tutorials/your-system.md
      - A shield in your control loop: tutorials/shield-loop.md
      - From trajectory logs to a Σ model: tutorials/logs-to-sigma.md
      - Recorded transitions (no simulator): tutorials/recorded-transitions.md
      - Several barriers and relative degree two: tutorials/several-barriers.md
      - When your model's f is wrong: tutorials/model-mismatch.md
      - Sweeps on a Dask cluster: tutorials/dask-sweeps.md
      - Verifying a fitted model: tutorials/verifying.md
  - Concepts:
      - The estimators: concepts/estimators.md
      - Margins and what they guarantee: concepts/margins.md
      - The oracle rule: concepts/oracle-rule.md
      - Reproducibility: concepts/reproducibility.md
  - Reference:
      - Python API: reference/api.md
      - Modules beyond the top level: reference/modules.md
      - Command line: reference/cli.md
      - Experiment TOML schema: reference/schema.md
  - Design decisions (measured): decisions.md
