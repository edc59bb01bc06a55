site_name: ncptc-jax
site_description: Robust composite adaptive predefined-time control (NCLPTC) of n-link robot arms in JAX, with MuJoCo MJX plants
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    scheme: default

# the generator of the results pages and the hook are code, not pages
exclude_docs: |
  gen_results.py
  hooks.py
  __pycache__/

hooks:
  - docs/hooks.py

validation:
  omitted_files: info   # a page not in the nav is still built (pages being added: add them to nav)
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
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
  - mkdocs-jupyter:
      include: ["notebooks/*.ipynb"]
      execute: false
      include_source: false
      cache: false

nav:
  - Getting started: index.md
  - Your own arm: own-arm.md
  - The method: method.md
  - Baselines: baselines.md
  - Real time: realtime.md
  - Tuning: tuning.md
  - Identification: identification.md
  - Robustness: robustness.md
  - Monte Carlo sweeps: sweeps.md
  - Certified performance: certify.md
  - Performance: performance.md
  - Developer guide: developer.md
  - API reference: api.md
  - Results:
      - results/index.md
      - The paper's cases: results/cases.md
      - Tuned comparison: results/compare_tuned.md
      - Excitation: results/excitation.md
      - Throughput: results/throughput.md
      - Real time: results/realtime.md
      - Robustness: results/robustness.md
      - Tuning: results/tuning.md
      - Monte Carlo sweeps: results/sweeps.md
      - Certified performance: results/certify.md
  - Notebooks:
      - notebooks/01_reproduce_paper.ipynb
      - notebooks/02_interval_excitation.ipynb
      - notebooks/03_gain_tuning.ipynb
      - notebooks/04_monte_carlo.ipynb
      - notebooks/05_nlink_mjx.ipynb
      - notebooks/06_robustness.ipynb
