site_name: pcreg
site_description: Rigid point cloud registration with MT-PCR (Mamba + Transformer on Z-order serialized superpoints) and classical baselines.
repo_name: pcreg
strict: true
exclude_docs: |
  benchmarks/
theme:
  name: material
  font: false
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Architecture: architecture.md
  - User guide:
      - Registrators: guide/registration.md
      - Datasets and pair generators: guide/datasets.md
      - Benchmark datasets: guide/benchmark-datasets.md
      - Training data: guide/training-data.md
      - Serialization: guide/serialization.md
      - Neural building blocks: guide/neural-blocks.md
      - The MT-PCR network: guide/mtpcr.md
      - Using the authors' checkpoints: guide/upstream.md
      - Training losses: guide/losses.md
      - Training: guide/training.md
      - Evaluation: guide/evaluation.md
      - Neighbour operations: guide/ops.md
      - Geometry and solvers: guide/geometry-and-solvers.md
      - Metrics: guide/metrics.md
      - Data, I/O and validation: guide/data-and-io.md
      - Visualization: guide/visualization.md
  - API reference:
      - pcreg.registration: api/registration.md
      - pcreg.registration.learned: api/registration-learned.md
      - pcreg.registration.evaluation: api/registration-evaluation.md
      - pcreg.registration.voting: api/registration-voting.md
      - pcreg.features: api/features.md
      - pcreg.serialization: api/serialization.md
      - pcreg.ops: api/ops.md
      - pcreg.geometry: api/geometry.md
      - pcreg.solvers: api/solvers.md
      - pcreg.metrics: api/metrics.md
      - pcreg.data and pcreg.io: api/data-io.md
      - pcreg.data benchmark readers: api/data-benchmarks.md
      - pcreg.data training data: api/data-training.md
      - pcreg.validation and pcreg.exceptions: api/validation.md
      - pcreg.viz and pcreg.cli: api/viz-cli.md
      - pcreg.nn.scan: api/nn-scan.md
      - pcreg.nn.mamba: api/nn-mamba.md
      - pcreg.nn.attention: api/nn-attention.md
      - pcreg.nn.hybrid: api/nn-hybrid.md
      - pcreg.nn.kpconv: api/nn-kpconv.md
      - pcreg.nn.backbone: api/nn-backbone.md
      - pcreg.nn.keypoints: api/nn-keypoints.md
      - pcreg.nn.matching: api/nn-matching.md
      - pcreg.nn.compatibility: api/nn-compatibility.md
      - pcreg.nn.coarse: api/nn-coarse.md
      - pcreg.nn.flops: api/nn-flops.md
      - pcreg.losses: api/losses.md
      - pcreg.models: api/models.md
      - pcreg.training: api/training.md
  - Benchmarks: benchmarks.md
  - Gallery: gallery.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.snippets:
      base_path: ["docs"]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
