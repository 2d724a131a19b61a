site_name: yoloz
site_description: YOLO-Z, swappable YOLOv5 components for small-object detection
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: readthedocs
  navigation_depth: 3
nav:
  - Overview: index.md
  - Models: models.md
  - Data: data.md
  - Training: training.md
  - Evaluation: evaluation.md
  - Export and runtimes: export.md
  - Configuration: configuration.md
  - The study: study.md
  - Architecture: architecture.md
  - Design choices: choices.md
  - Coming from YOLOv5: yolov5.md
  - API reference: api.md
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
