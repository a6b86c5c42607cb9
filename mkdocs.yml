site_name: dvlora
site_description: DV-LoRA and ConvNeck adapters as a PEFT method, and the EndoDAC endoscopic depth recipe
docs_dir: docs
site_dir: site
strict: true
# The guides' code is executed by tests/test_docs.py; the API pages render the code's docstrings.
nav:
  - Home: index.md
  - Guides:
      - Adapt any ViT with DV-LoRA: guides/adapt-a-vit.md
      - Train EndoDAC on SCARED: guides/train-on-scared.md
      - Your own endoscope: guides/your-endoscope.md
      - Several endoscopes, one backbone: guides/several-endoscopes.md
      - The method, explained: guides/method.md
  - Reference:
      - The dvlora PEFT method: dvlora.md
      - The EndoDAC recipe: recipe.md
      - Fidelity to the paper and the reference code: fidelity.md
      - Benchmarks: benchmarks.md
  - API:
      - dvlora: api/dvlora.md
      - endodac_recipe: api/endodac_recipe.md
      - endodac_recipe.models: api/models.md
      - endodac_recipe.data: api/data.md
      - Training, evaluation, export, inference: api/pipeline.md
      - Geometry, losses, metrics, outputs: api/building-blocks.md
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      # benchmarks/README.md lives beside its scripts; docs/benchmarks.md includes it.
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              # Some Args sections group parameters ("height, width: ..."); each still renders.
              warn_unknown_params: false
              warn_missing_types: false
            extensions:
              - docs/griffe_dvlora.py
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            show_if_no_docstring: true
            members_order: source
            heading_level: 2
            filters: ["!^_"]
            # DVLoraModel inherits its constructor from PEFT's BaseTuner: load PEFT so its signature renders.
            preload_modules: [peft]
# The griffe extension above is build code, not a page.
exclude_docs: |
  *.py
