# The documentation site: `pip install -r docs/requirements.txt && mkdocs build --strict`
# (CI builds it so; a broken link or a missing reference fails).
site_name: smartbeam
site_description: Active vibration control of piezo-actuated smart structures, simulated.
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Commands: commands.md
  - Scenario format: scenario-format.md
  - What is simulated: what-is-simulated.md
  - Metrics: metrics.md
  - Tuning: tune.md
  - Deploying a controller: export.md
  - From measurements to a model: identify.md
  - Exit codes, limits and safe output: output-and-limits.md
  - The paper: paper-notes.md
  - Testing: testing.md
  - Bad input: bad-input.md
  - For developers: developers.md
  - Reference:
      - Scenario: reference/scenario.md
      - Command line: reference/cli.md
      - Python API: reference/api.md
exclude_docs: |
  _generate.py
  requirements.txt
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            heading_level: 3
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
