site_name: dirigid_jax
site_description: Directional-rigidity models and constrained controllers for rope and cloth, in JAX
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
  - Conventions: conventions.md
  - Models: models.md
  - Constraints and controllers: controllers.md
  - Ground truth: ground_truth.md
  - Tasks, loop and experiments: experiments.md
  - Library uses: library.md
  - Horizon control: horizon.md
  - API reference: api.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            heading_level: 3
            members_order: source
            filters: ["!^_"]
markdown_extensions:
  - tables
  - admonition
  - pymdownx.superfences
