# Uses the project's own .venv (make setup), so hooks run the pinned ruff and mypy.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format
        language: system
        types: [python]
        files: ^pytest_pbs/
      - id: mypy
        name: mypy
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
      - id: import-linter
        name: import-linter (the layers of docs/architecture.md)
        entry: .venv/bin/lint-imports
        language: system
        types: [python]
        pass_filenames: false
      - id: options-page
        name: docs/options.md matches the option tables (regenerate with python -m pytest_pbs.options.page docs/options.md)
        entry: .venv/bin/python -m pytest -q -p no:cacheprovider -p no:randomly tests/unit/test_options_page.py
        language: system
        files: ^(pytest_pbs/options/|docs/options\.md$)
        pass_filenames: false
