# The API reference and tutorial site: `mkdocs build --strict` (offline), `mkdocs serve` to browse.
site_name: infomarl
site_description: Information-driven multi-agent sensing in JAX
site_dir: build/site            # git-ignored, like the other build outputs
docs_dir: docs
strict: true
exclude_docs: |
  /_griffe/
  /_hooks/
hooks:
  - docs/_hooks/tutorials.py

theme:
  name: material
  font: false                   # no web fonts: the site reads offline
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest

markdown_extensions:
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.details

plugins:
  - search
  - mkdocs-jupyter:
      execute: false            # notebooks are committed with their outputs (nbmake runs them)
      include: ["tutorials/*.ipynb"]
      include_source: true      # a download link to the .ipynb
      cache_dir: build/mkdocs-jupyter-cache
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]            # infomarl/ and benchmarks/ from the repository root
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false   # types live in the signatures, not the docstrings
            extensions:
              - docs/_griffe/infomarl_docs.py:InfomarlDocs
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            members_order: source
            show_submodules: false
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: false
            filters: public           # a module's __all__ when it has one, else no _names
            summary: true
            heading_level: 2

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

# docs/tutorials is a link to ../notebooks: every notebook there renders with its outputs and
# is listed under Tutorials (docs/_hooks/tutorials.py adds the ones not named below).
# docs/reference/*.md hold one `::: module.path` directive each; add a module = add a file
# and a line below.
nav:
  - Home: index.md
  - Concepts: concepts.md
  - Tutorials:
      - Quickstart: tutorials/01_quickstart.ipynb
      - Decentralized inference: tutorials/02_decentralized.ipynb
      - Plume models and sensors: tutorials/03_plume_models_and_sensors.ipynb
      - NUTS and diagnostics: tutorials/04_nuts_and_diagnostics.ipynb
      - Information: tutorials/05_information.ipynb
      - Your own planner: tutorials/06_custom_planner.ipynb
      - VM3-AC and MASAC: tutorials/07_vm3ac.ipynb
      - The hybrid layer: tutorials/08_hybrid.ipynb
  - Benchmarks: benchmarks.md
  - API reference:
      - reference/index.md
      - infomarl.plumes: reference/plumes.md
      - infomarl.plumes.otto: reference/plumes.otto.md
      - infomarl.plumes.puff: reference/plumes.puff.md
      - infomarl.plumes.scenarios: reference/plumes.scenarios.md
      - infomarl.inference: reference/inference.md
      - infomarl.inference.belief: reference/inference.belief.md
      - infomarl.inference.particle_filter: reference/inference.particle_filter.md
      - infomarl.inference.mcmc: reference/inference.mcmc.md
      - infomarl.inference.information: reference/inference.information.md
      - infomarl.inference.decentralized: reference/inference.decentralized.md
      - infomarl.inference.diagnostics: reference/inference.diagnostics.md
      - infomarl.inference.grid: reference/inference.grid.md
      - infomarl.envs: reference/envs.md
      - infomarl.envs.plume_search: reference/envs.plume_search.md
      - infomarl.envs.hybrid: reference/envs.hybrid.md
      - infomarl.policies: reference/policies.md
      - infomarl.policies.heuristics: reference/policies.heuristics.md
      - infomarl.policies.hybrid: reference/policies.hybrid.md
      - infomarl.policies.vm3ac: reference/policies.vm3ac.md
      - infomarl.experiments: reference/experiments.md
      - infomarl.tree: reference/tree.md
