site_name: flowjax
site_description: Differentiable design and control of incompressible flow fields for computer animation, in JAX.
repo_name: flowjax
strict: true
exclude_docs: |
  _griffe/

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
    - toc.follow
  palette:
    - scheme: default
      primary: indigo
      toggle:
        icon: material/weather-night
        name: Switch to dark mode
    - scheme: slate
      primary: indigo
      toggle:
        icon: material/weather-sunny
        name: Switch to light mode

nav:
  - Overview: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Architecture: architecture.md
  - Tutorials:
      - tutorials/index.md
      - Design a flow with splines: tutorials/splines.md
      - Turbulence: tutorials/turbulence.md
      - Blending with simulation: tutorials/blending-with-simulation.md
      - Inverse design: tutorials/inverse-design.md
      - Export to Blender: tutorials/export-to-blender.md
  - Guides:
      - Scene files: scene-format.md
      - Stored simulation runs: simulation-format.md
      - Particle caches: particle-cache.md
      - The interactive editor: editor.md
      - Performance and scale: performance.md
  - Thesis map: thesis-map.md
  - Experiments: experiments.md
  - Changelog: changelog.md
  - API:
      - Fields and operators: api/fields.md
      - Point primitives: api/primitives.md
      - Rigid motion: api/motion.md
      - Splines: api/splines.md
      - Time: api/time.md
      - Advection, emitters and meshes: api/advection.md
      - Lattices: api/grid.md
      - Simulated fields: api/simulated-fields.md
      - Grid fluid simulation: api/simulation.md
      - Turbulence: api/turbulence.md
      - Sharding across devices (flowjax.parallel): api/parallel.md
      - Visualization (flowjax.viz): api/visualization.md
      - Rendering and files (flowjax.render, flowjax.io): api/output.md
      - Inverse design: api/design.md
      - Scene files: api/scene.md
      - The editor: api/editor.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.arithmatex:
      generic: true

extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/_griffe/equinox_init.py:EquinoxInit
            # Docstrings are Markdown in the equinox style (`**Arguments:**` lists),
            # so they are passed through unparsed.
            docstring_style: null
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_bases: false
            members: false
            members_order: source
            heading_level: 3
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            merge_init_into_class: true
