site_name: lqrl
site_description: Lyapunov-aware quantum reinforcement learning for adaptive cruise control
repo_name: lqrl
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  figures.json
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocs-jupyter:
      execute: true
      include_source: true
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            docstring_style: google
            show_if_no_docstring: false
            filters: ["!^_"]

hooks:
  - tools/docs_hooks.py

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - The CLI workflow: tutorials/cli.md
      - The Python API: tutorials/python-api.md
      - Gymnasium and Stable-Baselines3: tutorials/gymnasium.md
      - The notebook: tutorials/explore.ipynb
  - Concepts:
      - The plant and the car: concepts/vehicle.md
      - Training: concepts/training.md
      - Many seeds and sweeps: concepts/populations.md
      - Safety shield: concepts/safety.md
      - Stability certificate: concepts/stability.md
      - The circuit, noise and shots: concepts/circuit.md
      - Platoons and string stability: concepts/platoons.md
      - Traffic in SUMO: concepts/traffic.md
      - Exporting a policy: concepts/export.md
  - Reference:
      - Command line: reference/cli.md
      - Config keys: reference/config.md
      - Python API: reference/api.md
  - Results:
      - Overview: results/index.md
      - The demo: results/demo.md
      - Classical controllers: results/controllers.md
      - Training speed: results/training-speed.md
      - Circuit benchmark: results/circuit-benchmark.md
  - Reproducing the paper: reproducing.md
  - Development: development.md
  - Changelog: changelog.md
