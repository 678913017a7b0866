site_name: kbm_torch
site_description: Kinematic and Dynamic Bézier Maps in PyTorch
docs_dir: docs
strict: true
validation:  # every link and anchor of the pages must resolve (warnings fail the strict build)
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
exclude_docs: |
  *.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
hooks:
  - docs/hooks.py  # adds notebooks/*.ipynb (outside docs/) to the site
plugins:
  - search
  - mkdocs-jupyter:
      include: ["notebooks/*.ipynb"]
      execute: false  # rendered with the outputs committed in the notebooks
      include_source: true
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false  # the types are in the signatures
              warn_unknown_params: false  # "a, b: ..." documents several parameters in one entry
              returns_multiple_items: false  # a Returns section is one description over several lines
            show_if_no_docstring: true  # every name of __all__, documented or not
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
            extensions:
              - docs/griffe_roles.py:SphinxRoles  # :class:`...` roles -> cross-references
nav:
  - Overview: index.md
  - Guide:
      - Kinematics: kinematics.md
      - Inverse kinematics: ik.md
      - Decomposition: decomposition.md
      - Bayesian KBM: bayesian.md
      - Calibration from few measurements: calibration.md
      - Online learning at control rates: online.md
      - Dynamics: dynamics.md
      - Lightning: lightning.md
      - GPUs, compile, export: export.md
      - scikit-learn: sklearn.md
      - Design: design.md
  - Notebooks:
      - Tour: notebooks/tour.ipynb
      - KBM vs MLP: notebooks/01_kbm_vs_mlp.ipynb
      - Lightning training: notebooks/02_lightning_training.ipynb
      - Dynamics: notebooks/03_dynamics.ipynb
      - Reaching while learning: notebooks/04_reaching.ipynb
      - Calibration from your own CSV: notebooks/05_calibration.ipynb
  - API reference:
      - kbm_torch: api/index.md
      - basis: api/basis.md
      - models: api/models.md
      - solvers: api/solvers.md
      - decomposition: api/decomposition.md
      - robots: api/robots.md
      - ik: api/ik.md
      - calibration: api/calibration.md
      - online: api/online.md
      - dynamics, metrics, transforms: api/contracts.md
      - baselines: api/baselines.md
      - datasets: api/datasets.md
      - data: api/data.md
      - lightning: api/lightning.md
      - sklearn: api/sklearn.md
