site_name: dcjax
site_description: A JAX-vectorised, differentiable simulator of multirotors with actuation delays and the controllers that compensate for them.
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - The model: model.md
  - Commands:
      - reproduce: reproduce.md
      - sweep: sweep.md
      - tune: tune.md
      - margin: margin.md
      - identify: identify.md
      - replay: replay.md
      - vehicle files: vehicles.md
      - config vocabulary: config.md
  - Python API: api.md
  - Examples: examples.md
  - Benchmarks: benchmarks.md
  - Bad input, faults and long runs: errors.md
  - Tests: testing.md
  - Limitations: limitations.md
  - Glossary: glossary.md
  - Development notes:
      - replay: notes/replay.md
      - benchmarks: notes/benchmarks.md
      - identify: notes/identify.md
# mermaid from the site itself (docs/js/mermaid/NOTICE), so that diagrams render offline
extra_javascript:
  - js/mermaid/mermaid.min.js
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false   # array-like arguments carry their units in the text
              returns_multiple_items: false   # a Returns section is one item, as written
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            heading_level: 3
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
