# The docs site (issue 35): `mkdocs build --strict` (CI: tests/test_docs_site.py). The how-to pages are
# docs/*.md as they are; the home page, the configuration, CLI and result-field references and the
# notebooks' pages are generated at build time from the package itself (docs/gen_pages.py), so
# nothing is written twice.
site_name: jaxhybrid
site_description: Adaptive passivity-based hybrid pose/force control as a batched, differentiable JAX simulator
docs_dir: docs
site_dir: site
exclude_docs: |
  gen_pages.py
  notebooks/*.ipynb
hooks:
  - docs/gen_pages.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
validation:
  links:
    not_found: warn
    anchors: info
nav:
  - Home: index.md
  - How-to:
      - Robots, surfaces, tasks: robots.md
      - Control laws, baselines and your own: laws.md
      - Monte-Carlo sweeps: sweeps.md
      - Rare failures and worst cases: rare.md
      - Gain tuning: tuning.md
      - Videos and figures: visualization.md
  - Notebooks:
      - The paper case: notebooks/paper_case.md
      - Your robot, from a model file to a sweep: notebooks/your_robot.md
      - Tuning, before and after: notebooks/tuning.md
      - A gradient study: notebooks/gradient_study.md
  - Reference:
      - Python API: reference/api.md
      - Result fields and units: reference/fields.md
      - Configuration: reference/config.md
      - Command line: reference/cli.md
  - Design: design.md
  - Performance: performance.md
