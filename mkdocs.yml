site_name: ovs_jax
site_description: Optimal visual servoing for differentially flat vehicles, in JAX
repo_url: https://github.com/ovs-jax/ovs_jax
docs_dir: docs
site_dir: build/site
strict: true
nav:
  - Home: index.md
  - Design notes: design.md
  - Adding a vehicle: vehicles.md
  - Hard constraints: constraints.md
  - Sweeps on many cores and clusters: parallel.md
  - Studies (noise, calibration, IBVS, trade-off): studies.md
  - A moving target: moving.md
  - On a vehicle (the servo): robot.md
  - Closed-loop gradients and tuning: tuning.md
  - Benchmarks: benchmarks.md
  - API reference:
      - Top level: api/index.md
      - geometry: api/geometry.md
      - vehicles: api/vehicles.md
      - planning: api/planning.md
      - perception: api/perception.md
      - world: api/world.md
      - servoing: api/servoing.md
      - robot: api/robot.md
      - simulation: api/simulation.md
      - experiments: api/experiments.md
exclude_docs: |
  sweep/
  sweep_track/
  sweep_car/
  sweep_car_rendered/
  sweep_clearance/
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            merge_init_into_class: true
            show_signature_annotations: false
markdown_extensions:
  - tables
  - toc:
      permalink: true
