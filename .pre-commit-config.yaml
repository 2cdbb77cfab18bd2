# pre-commit (https://pre-commit.com): the checks CI runs, before each commit.
#   pip install -e '.[test]' pre-commit && pre-commit install
# The hooks run the ruff and mypy of the project's environment: the versions pyproject.toml pins for CI
# (ruff 0.17, mypy 2.x), so a commit is checked exactly as CI checks it.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check (pinned in pyproject.toml)
        entry: ruff check twomass tests
        language: system
        types: [python]
        pass_filenames: false
      - id: mypy
        name: mypy (pinned in pyproject.toml)
        entry: mypy
        language: system
        types: [python]
        pass_filenames: false
