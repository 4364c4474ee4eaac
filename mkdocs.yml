site_name: snnctl
site_description: Spiking basal-ganglia controllers that learn online by R-STDP, on a simulated and a real ball-on-plate.
repo_name: snnctl
docs_dir: docs
strict: true
exclude_docs: |
  results/data/*.md

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.snippets:
      base_path: [docs]
      check_paths: true

hooks:
  - docs/hooks.py

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            members_order: source
            docstring_style: sphinx
            show_signature_annotations: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Workflows:
      - Simulation: workflows/simulation.md
      - PPO: workflows/ppo.md
      - Serial line and the emulator: workflows/serial.md
      - A real plate: workflows/real-plate.md
      - Firmware and hardware-in-the-loop: workflows/firmware.md
      - Sweeps (local and Slurm): workflows/sweeps.md
      - Training: workflows/training.md
      - Experiments: workflows/experiments.md
      - NIR export: workflows/nir.md
      - Other tasks (CartPole, ball-and-beam): workflows/tasks.md
  - Reference:
      - Configuration: configuration.md
      - Run folders: reference/run-folder.md
      - The plant: reference/physics.md
      - The serial protocol: reference/protocol.md
      - The network and its rule: reference/network.md
      - The metrics: reference/metrics.md
      - Architecture: reference/architecture.md
      - Adding a plant: reference/adding-a-plant.md
      - Security: reference/security.md
      - Python API: reference/api.md
  - Results:
      - Overview: results/index.md
      - Learning curves: results/learning-curves.md
      - Paper comparison: results/paper-comparison.md
      - Decision design: results/design.md
      - Speed: results/speed.md
