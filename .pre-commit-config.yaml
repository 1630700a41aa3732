# `pip install pre-commit && pre-commit install`, once: every commit is then formatted and linted as .ci/run
# checks it, with the ruff that requirements.txt pins.
repos:
  - repo: local
    hooks:
      - id: ruff-format
        name: ruff format
        entry: ruff format
        language: system
        types: [python]
      - id: ruff-check
        name: ruff check
        entry: ruff check
        language: system
        types: [python]
