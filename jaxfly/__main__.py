"""``python -m jaxfly`` runs the CLI."""

from jaxfly.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
