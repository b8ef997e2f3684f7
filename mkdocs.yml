# The docs site: `.venv/bin/mkdocs build --strict` (scripts/test.sh builds it; warnings fail).
# `.venv/bin/mkdocs serve` previews it at http://127.0.0.1:8000.
site_name: oldpf_td
site_description: Online-learning differentiable particle filters as TorchRL/tensordict components
docs_dir: docs
site_dir: site

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            extensions: [docs/griffe_markdown.py]  # doctests as code, Sphinx roles plain (run from the repo root)
            docstring_style: google
            docstring_options:
              warn_missing_types: false  # the signatures' annotations are the types; a few are left out
              returns_multiple_items: false  # a Returns section is one description
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            heading_level: 4  # under the API page's ### sections
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            filters: ["!^_"]

markdown_extensions:
  - admonition
  - attr_list
  - pymdownx.highlight
  - pymdownx.superfences
  - toc:
      permalink: true

# A link that leads nowhere on the site fails the build under --strict: a missing page or anchor,
# and a link to a file outside docs/ (write those as code spans: `examples/custom_dpf.py`). Only
# links mkdocs cannot classify (a folder: results/README.md's `data/`) are left as notes.
validation:
  nav:
    omitted_files: info
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: info

exclude_docs: |
  *.py

# Pages reached through links, not the navigation: the results' tables and studies, the bad
# inputs' record and the diagnosis (the build checks their links like any page's).
not_in_nav: |
  /bad-inputs.md
  /online-learning-diagnosis.md
  /results/table_*.md
  /results/reference_convergence.md
  /results/tracking-diagnosis.md
  /results/data/**/*.md

nav:
  - Home: index.md
  - Concepts: concepts.md
  - API reference: api.md
  - How-tos:
      - A custom DPF: custom-dpf.md
      - A real series, learned online: howto-real-data.md
      - Learning parameters online: howto-learn-parameters.md
      - Which resampler: resampling.md
      - Your own stream, checkpoints and resume: live-streams.md
      - Many streams: many-streams.md
      - Research add-ons as plug-ins: plugins.md
      - Logging to wandb: wandb.md
      - Sweeps: sweeps.md
  - Reliability: reliability.md
  - Speed: speed.md
  - Model protocol: model-protocol.md
  - Layout: layout.md
  - Results:
      - Report: results/report.md
      - Results index: results/README.md
