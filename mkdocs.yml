site_name: eaip_torch
site_description: Environment-adaptive Interaction Primitives (EaIPs) in PyTorch
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts (paper ↔ code): concepts.md
  - How-to guides:
      - Your own recordings (NPZ, CSV, ROS bag): how-to/recordings.md
      - Learning the hyperparameters: how-to/hyperparameters.md
      - Sweeps, from a laptop to Slurm: how-to/sweeps.md
      - The real-time loop: how-to/real-time.md
      - Your own environment likelihood: how-to/environment-likelihood.md
  - Examples: examples.md
  - Figures: figures.md
  - API reference: reference.md
  - Changelog: changelog.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
      dedent_subsections: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # the docstrings give shapes in prose ("theta (..., d)") and group arguments
            # ("alpha_y, beta_y: ..."), which griffe's Google parser would flag
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
            heading_level: 3
