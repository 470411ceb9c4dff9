# The documentation site: `mkdocs build --strict -f docs/mkdocs.yml` (install with `pip install -e ".[docs]"`),
# or `mkdocs serve -f docs/mkdocs.yml` while editing. The pages are the Markdown files of docs/ at their
# repository paths (docs/guide.md is guide.md): mkdocs does not allow docs_dir to be the folder that holds this
# file, so docs_dir is docs/reference/ and hooks.py adds every other page of docs/ (see there).
site_name: torchclf
site_description: Dual, approximately closed-loop MPC for stochastic nonlinear systems with batched UKF belief trees
docs_dir: reference
site_dir: site                    # docs/site/, git-ignored
strict: true
hooks:
  - hooks.py
watch:
  - .
  - ../torchclf

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.suggest

nav:
  - Home: index.md
  - Guide: guide.md
  - Architecture: architecture.md
  - Reliability: reliability.md
  - Tests: testing.md
  - Results:
      - results/index.md
      - Table I and Figs. 3-5: results/table_i.md
      - Horizon and unscented transform: results/sweeps.md
      - Chance constraints: results/chance.md
      - Measurement branching: results/branching.md
      - Planning speed: results/planners.md
      - Kernel timing: results/kernel.md
      - The unknown gain: results/unknown_gain.md
      - Peers (MPPI, NMPC): results/peers.md
      - The quick job: results/quick_job.md
      - The confirmatory study: results/confirmatory.md
  - Examples: examples.md
  - API reference:
      - reference/index.md
      - models: reference/models.md
      - beliefs: reference/beliefs.md
      - filters: reference/filters.md
      - tree: reference/tree.md
      - optimizers: reference/optimizers.md
      - planners: reference/planners.md
      - sim: reference/sim.md
      - report: reference/report.md
      - runs: reference/runs.md
  - Changelog: changelog.md

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.snippets:             # examples.md shows the scripts of docs/examples/
      base_path: [!relative $config_dir]
      check_paths: true

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [..]
          options:
            extensions:
              - hooks.py:ShapeBrackets       # shapes such as [steps+1][n] stay text
            docstring_options:
              warn_missing_types: false      # Args: without annotations in the signature are fine
              warn_unknown_params: false     # Args: may name two parameters at once ("initial_mean, initial_cov:")
            docstring_style: google
            docstring_section_style: list
            show_if_no_docstring: true       # every public member, documented or not
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_bases: true
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: false
            filters: ["!^_"]
            heading_level: 2
