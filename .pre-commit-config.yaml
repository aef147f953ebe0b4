# Contributors: `pip install pre-commit && pre-commit install` runs these on every commit.
# The hooks call the ruff of the development environment (`pip install -e ".[dev]"`), so
# the lint rules and the ruff version are the ones .ci/run uses.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check (pyproject.toml's rules)
        entry: ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: system
        types: [python]
  - repo: https://github.com/pre-commit/pre-commit-hooks
    rev: v4.6.0
    hooks:
      - id: trailing-whitespace
      - id: end-of-file-fixer
      - id: check-yaml
      - id: check-toml
