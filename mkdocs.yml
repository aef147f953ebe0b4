site_name: difftune-torch
site_description: Auto-tune feedback-controller gains by differentiating the closed loop (DiffTune+ in PyTorch)
repo_name: difftune-torch
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.highlight
hooks:
  - docs_build/hooks.py
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # "lower, upper: ..." documents two parameters in one entry; the types are in the signatures
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            extensions:
              - docs_build/sphinx_roles.py:SphinxRoles
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            show_if_no_docstring: false
            show_submodules: false
# Pages in the nav that are not in docs/ yet are left out by docs_build/hooks.py.
nav:
  - Home: index.md
  - Tutorials:
      - Tune the Dubins car: tutorials/tune-the-car.md
      - Your own system: tutorials/your-own-system.md
      - Your MuJoCo robot: tutorials/mujoco.md
      - Tuning from logged data: tutorials/tuning-from-logs.md
      - The optimizers in your own torch project: tutorials/optimizers-in-your-project.md
  - How-to:
      - Noisy sensors, an EKF, a plant that is not the model: how-to/noise-and-estimation.md
      - Look at runs in TensorBoard: how-to/tensorboard.md
      - Deployable gains: how-to/deployable-gains.md
      - Run on a cluster: how-to/cluster.md
  - Reference:
      - The command line: reference/runner.md
      - Defaults: reference/defaults.md
      - The optimizers: reference/optimizers.md
      - API:
          - Tuning: reference/api/tuning.md
          - Systems, controllers, references: reference/api/models.md
          - Estimation: reference/api/estimation.md
          - Optimizers: reference/api/optim.md
          - Runner: reference/api/runner.md
  - Explanation:
      - The method: explanation/method.md
      - Architecture: explanation/architecture.md
      - The paper reproduction: explanation/paper-reproduction.md
      - Noise and Monte Carlo: explanation/monte-carlo.md
  - Lab notes:
      - About these notes: lab-notes/index.md
      - The optimizers: lab-notes/optimizers.md
      - The quadrotor setting: lab-notes/quadrotor-setting.md
      - Speed: lab-notes/speed.md
