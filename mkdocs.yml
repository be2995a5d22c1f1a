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
  - Concepts:
      - The paper's equations, beside the code: concepts.md
      - Where the paper is loose: choices.md
      - The phase, and a future from the present: phase-and-present.md
      - Via-points and goals: via-points.md
      - Streaming, with the robot's state: streaming.md
      - Noise selection (auto): noise.md
      - Several skills in one model: mixture.md
  - How-to guides:
      - Your own recordings (NPZ, CSV, ROS bag): how-to/recordings.md
      - Learning the hyperparameters: how-to/hyperparameters.md
      - Sweeps, from a laptop to Slurm: how-to/sweeps.md
      - The real-time loop: how-to/real-time.md
      - Your own environment likelihood: how-to/environment-likelihood.md
  - Commands and configs: commands.md
  - Examples: examples.md
  - Results:
      - "Section IV: the toy study": results.md
      - "Section V: Baxter": baxter.md
      - "LASA handwriting": lasa.md
      - Robustness: robustness.md
      - Performance and scaling: performance.md
      - Figures: figures.md
  - API reference: reference.md
  - Tests:
      - The tests: tests.md
      - Mutation report: mutation-report.md
  - Changelog: changelog.md
# the griffe extension below is code for the build, not a page
exclude_docs: |
  *.py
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
            # "auto" defaults, one table row per grouped parameter, reST tables: docs/griffe_eaip.py
            extensions:
              - docs/griffe_eaip.py:EaipDocs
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
