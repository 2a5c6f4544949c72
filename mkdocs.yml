site_name: napari-usignal3d
site_description: Cellular harmonics for napari and Python - morphology-invariant spectra of signals on 3D cell surfaces
strict: true
docs_dir: docs
site_dir: site

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
  palette:
    - scheme: default
      primary: teal
      accent: cyan

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - gallery:
      examples_dirs: docs/examples
      gallery_dirs: docs/tutorials
      filename_pattern: /plot_
      within_subsection_order: FileNameSortKey
      capture_repr: []
      abort_on_example_error: true
      matplotlib_animations: false
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            heading_level: 3
            members_order: source
            show_signature_annotations: false
            separate_signature: true

exclude_docs: |
  examples/
  hooks/

not_in_nav: |
  /tutorials/mg_execution_times.md

validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

hooks:
  - docs/hooks/cli_help.py

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials: tutorials
  - Command line: cli.md
  - Topics:
      - Many cells in one image: many-cells.md
      - Meshes from other tools: mesh-files.md
      - Batches on a cluster: cluster.md
      - Shape signals: shape-signals.md
      - TIFF layouts and units: tiff-layouts.md
      - Tables and their columns: tables.md
      - Surface topology: surface-topology.md
      - Segmentation modes: segmentation.md
      - Intensity modes: intensity-modes.md
      - Input checks and limits: input-checks.md
      - Growing a basis, and its memory: basis-growth-and-memory.md
      - "napari: a whole analysis in one window": napari-workflow.md
  - For users of u-signal3D (MATLAB): matlab-users.md
  - How it works: how-it-works.md
  - Performance: performance.md
  - Validation: validation.md
  - Python API:
      - reference/index.md
      - Workflows: reference/workflows.md
      - Images to surfaces: reference/images.md
      - Meshes: reference/meshes.md
      - Harmonics and spectra: reference/harmonics.md
      - Shape signals: reference/shape.md
      - Mapping: reference/mapping.md
      - Synthetic data: reference/synthetic.md
      - Statistics and plots: reference/statistics.md
      - Warnings and errors: reference/warnings.md
