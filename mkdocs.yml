# The documentation site: `pip install -e ".[docs]"`, then `mkdocs serve` (live, at
# http://127.0.0.1:8000) or `mkdocs build --strict` (into site/). CI builds it with --strict
# (.ci/run), so a broken link or anchor, or a docstring's Args naming a parameter its
# signature lacks, fails the build.
site_name: cuer_jax
site_description: Replay-centred off-policy RL in JAX (TD3/SAC with uniform, PER, CUER and CER replay)
docs_dir: docs
strict: true
exclude_docs: |
  *.py
# README.md, BENCHMARKS.md, RESULTS.md and the files pages link to join the site in
# docs/hooks.py, which also rewrites the pages' repository links to site paths.
hooks:
  - docs/hooks.py
watch:
  - README.md
  - BENCHMARKS.md
  - RESULTS.md
  - cuer_jax

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}

validation:
  omitted_files: info
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  not_found: warn

markdown_extensions:
  - toc:
      permalink: true
      # GitHub's heading ids, which the pages' #anchors were written against.
      slugify: !!python/object/apply:pymdownx.slugs.slugify {kwds: {case: lower}}
  - tables
  - admonition
  - attr_list
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.arithmatex

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # A documented parameter the signature does not have is a warning (an error
              # under --strict); missing types are not (the signatures carry them).
              warn_unknown_params: true
              warn_missing_types: false
            extensions:
              - docs/griffe_roles.py:SphinxRoles
            show_root_heading: true
            show_root_full_path: true
            show_source: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2

nav:
  - Home: index.md
  - Guide:
      - Replay layer: replay.md
      - A new sampler or agent: new-sampler.md
      - Run directory: run-directory.md
      - Checkpoints and failures: checkpoints.md
      - Gymnasium tasks: gymnasium.md
      - Experiments and reports: experiments.md
      - Cluster: cluster.md
      - Sweeps: sweeps.md
      - Scaling: scaling.md
      - GPU: gpu.md
      - The thesis protocol on a GPU: thesis-gpu.md
      - Testing: testing.md
      - Design: design.md
  - Example: examples/td3_cuer.md
  - Results:
      - results.md
      - Pendulum sampler comparison: reports/pendulum/report.md
      - Pendulum buffer sizes: reports/pendulum_buffer/report.md
      - Pendulum quota sweep: reports/pendulum_quota_sweep/report.md
      - Brax TD3 at rejax's sizes: reports/brax_td3_rejax/report.md
  - Benchmarks: benchmarks.md
  - API reference:
      - api/index.md
      - Replay: api/replay.md
      - Samplers: api/samplers.md
      - Agents: api/agents.md
      - Environments: api/envs.md
      - Trainer: api/trainer.md
