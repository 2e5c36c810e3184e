# The documentation site: `mkdocs build --strict` (the docs extra of pyproject.toml), or
# `mkdocs serve` to read it at http://127.0.0.1:8000. The reference pages (CLI, REST API,
# settings, package READMEs) are generated while it builds (scripts/docs_pages.py); the
# results pages are rendered from the stored runs by `shepherd report docs/grids -o docs/results`.
site_name: Shepherd
site_description: Reinforcement learning with a guiding controller, as a training service.
docs_dir: docs
site_dir: site
strict: true
use_directory_urls: false

hooks:
  - scripts/docs_pages.py

exclude_docs: |
  grids/*/runs/

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      primary: indigo
      toggle:
        icon: material/weather-sunny
        name: Light mode
  # No web fonts: the site is built and read without a network.
  font: false

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details

nav:
  - Home: index.md
  - User guide:
      - guide/index.md
      - Training: guide/training.md
      - Tasks and guides: guide/tasks.md
      - Settings: guide/settings.md
      - Run directories: guide/run-directory.md
      - Experiments and reports: guide/experiments.md
      - The supervisor: guide/supervisor.md
      - Simulator workers: guide/workers.md
      - The service and dashboard: guide/service.md
      - On a Ray cluster: guide/cluster.md
      - Export and evaluation: guide/export.md
  - Results:
      - results/index.md
      - FetchPush: results/push.md
      - FetchPickAndPlace: results/pickandplace.md
      - FetchSlide: results/slide.md
      - Ablations: results/ablations.md
      - "Slow guides: qfilter-min": results/slow-guides.md
      - Safety: results/safety.md
      - Stored runs: grids/README.md
  - Speed: speed.md
  - Design:
      - design/index.md
      - Where it departs from the paper: design/departures.md
  - Reference:
      - Command line: reference/cli.md
      - REST API: reference/api.md
      - Settings: reference/settings.md
      - Packages:
          - agent: reference/packages/agent.md
          - controllers: reference/packages/controllers.md
          - supervisor: reference/packages/supervisor.md
          - supervisor/estimators: reference/packages/supervisor-estimators.md
          - service: reference/packages/service.md
          - service/placement: reference/packages/service-placement.md
          - service/rest: reference/packages/service-rest.md
          - service/runs: reference/packages/service-runs.md
          - service/transport: reference/packages/service-transport.md
          - clients: reference/packages/clients.md
          - clients/cli: reference/packages/clients-cli.md
