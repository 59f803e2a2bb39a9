site_name: vsa_jax
site_description: Hybrid iLQR for robots with variable impedance actuators, on JAX
docs_dir: docs
strict: true

# Broken links and anchors between pages are warnings, hence errors under --strict.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Finding your way around: architecture.md
  - Concepts: concepts.md
  - Models: models.md
  - Experiments: experiments.md
  - Results: results.md
  - Constraints: constraints.md
  - Receding-horizon control: mpc.md
  - Adding a robot: adding_a_robot.md
  - Differentiating through the solver: differentiating.md
  - API reference:
      - Overview: api/index.md
      - Problems and solver: api/solver.md
      - Temporal optimisation: api/timing.md
      - Batch multi-start: api/multistart.md
      - Periodic gains: api/orbit.md
      - Receding-horizon control: api/mpc.md
      - Actuators: api/actuators.md
      - Models: api/models.md
      - Learning: api/learning.md
      - Saving and loading: api/io.md
      - XLA tuning: api/xla_tuning.md

theme:
  name: mkdocs

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # The package documents shapes and units in prose, not annotations.
              warn_missing_types: false
              # Docstring-parser warnings are not build errors while the docstrings are
              # being revised; set to true to list them (mkdocs build shows them).
              warnings: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true
            show_signature_annotations: false
            separate_signature: true

markdown_extensions:
  - toc:
      permalink: true
  - admonition
  - tables
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - pymdownx.highlight:
      use_pygments: true

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
