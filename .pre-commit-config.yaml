# The checks of `make lint`, run on commit: `pre-commit install` once, with the project's .venv.
# Local hooks only (the venv's pinned ruff and mypy; settings in pyproject.toml), so nothing is fetched.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
        files: ^(popesfm|pipelines|examples|tests)/
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check --force-exclude
        language: system
        types: [python]
        files: ^(popesfm|pipelines|examples|tests)/
      - id: mypy
        name: mypy popesfm
        entry: .venv/bin/mypy popesfm
        language: system
        pass_filenames: false
        types: [python]
        files: ^popesfm/
