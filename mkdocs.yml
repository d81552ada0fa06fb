# The documentation site: `make docs` builds it strict (a broken link or a missing page fails),
# as CI does. Reference pages marked "generated" are written from the code by
# `make docs-reference` (docs/gen/reference.py); a test fails when a committed one is stale.
site_name: grasp-twin
site_description: Digital twin, oracles and learned controllers for sensorless grasp-force control of a tendon-driven surgical grasper
repo_url: ""
docs_dir: docs
site_dir: build/site
strict: true
exclude_docs: |
  gen/
  experiments/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default

plugins:
  - search

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.superfences

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Guides:
      - Simulate and linearise: guides/simulate.md
      - Generate C: guides/codegen.md
      - Run the oracles and controllers: guides/controllers.md
      - Collect and train: guides/learning.md
      - The sensorless problem: guides/sensorless.md
      - Analyse and report: guides/analysis.md
      - The Python API: guides/python-api.md
  - Reference:
      - The model and its equations: reference/model.md
      - Transmission realism and sensors: reference/realism.md
      - Parameters (generated): reference/parameters.md
      - The environment (generated): reference/environment.md
      - Command line (generated): reference/cli.md
      - Builds, caches and portability: reference/builds.md
  - Results:
      - Overview: results/index.md
      - The paper's model: results/paper-model.md
      - Sensorless: results/sensorless.md
      - Learning: results/learning.md
      - Stability: results/stability.md
      - Speed: results/speed.md
  - Design record: design-record.md
  - Changelog: changelog.md
