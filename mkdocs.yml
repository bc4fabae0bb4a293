site_name: isps_torch
site_description: >-
  Learning-based incremental stabilization (delta-ISpS) of strict-feedback systems with exact Gaussian
  processes and backstepping, in PyTorch + GPyTorch.
# The repository's address, from the environment: the package has no public repository yet (docs/index.md,
# "How to cite"), and a guessed address would be a dead link in every page's header. Unset, the header has no
# repository link; `ISPS_TORCH_REPO_URL=https://... mkdocs build` adds it (tests/test_docs.py loads the config
# both ways).
repo_url: !ENV [ISPS_TORCH_REPO_URL, null]
copyright: >-
  isps_torch implements D. S. Sundarsingh, B. S. Dey and P. Jagtap, "Backstepping Design for Incremental
  Input-to-State Stabilization of Unknown Systems" (see How to cite on the home page).
docs_dir: docs
site_dir: site
strict: true
# every broken link or anchor is a warning, so --strict fails on it
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
# the gallery's timing page (mkdocs-gallery writes it beside the examples)
not_in_nav: |
  generated/gallery/mg_execution_times.md
# the build's own code, not pages
exclude_docs: |
  hooks/
  scripts/
  __pycache__/

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Theory: theory.md
  - Case studies: case-studies.md
  - How-to guides: how-to.md
  - Reference:
      - Configuration: reference/config.md
      - Run folder and metrics.json: reference/run-folder.md
      - Python API:
          - Overview: reference/api/index.md
          - Systems: reference/api/systems.md
          - Data: reference/api/data.md
          - GP models: reference/api/gp.md
          - Error bounds: reference/api/bounds.md
          - Controller: reference/api/control.md
          - Certificate: reference/api/certificate.md
          - Region and certified set: reference/api/region.md
          - Simulation: reference/api/simulation.md
          - Experiment: reference/api/experiment.md
          - Visualisation: reference/api/visualisation.md
  - Examples: generated/gallery
  - Benchmarks: benchmarks.md
  - Contributing: contributing.md

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
  palette:
    - scheme: default
      primary: indigo

# Build-time generation (docs/hooks/): the configuration reference from the pydantic models, the API
# reference from isps_torch.__all__, and every figure from docs/scripts/ (never pasted by hand).
hooks:
  - docs/hooks/generate.py

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true

extra_javascript:
  - javascripts/mathjax.js
  # MathJax from the docs extra (django-static-mathjax), served by docs/hooks/generate.py: no CDN, renders offline
  - javascripts/mathjax/tex-mml-chtml.js

plugins:
  - search
  # the examples gallery: examples/gallery/plot_*.py, executed at every build (small settings, seconds each);
  # each page shows the code, what it printed and its figures (tests/test_gallery.py runs the same scripts)
  - gallery:
      examples_dirs: examples/gallery
      gallery_dirs: docs/generated/gallery
      filename_pattern: /plot_
      ignore_pattern: _small\.py$
      within_subsection_order: FileNameSortKey
      abort_on_example_error: true
      remove_config_comments: true
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks/griffe_sphinx.py:SphinxToMarkdown
            docstring_style: google
            # The codebase documents related arguments together ("x, x_prime: ...") and leaves some untyped
            # (duck-typed controllers, models); griffe would warn on both. Everything else still warns.
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            docstring_section_style: list
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_symbol_type_heading: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            heading_level: 2
            line_length: 100
