# The checks CI runs on every submission (.ci/run), run before each commit:
#   pip install pre-commit && pre-commit install
# ruff's version is constraints.txt's, so the hook and CI format alike.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.8
    hooks:
      - id: ruff-check
        args: [--fix]
      - id: ruff-format
  - repo: local
    hooks:
      - id: import-linter
        name: layering contracts (import-linter)
        entry: lint-imports
        language: system
        pass_filenames: false
        types: [python]
