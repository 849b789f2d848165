"""``python -m jaxdem ...``: the same command line as the ``jaxdem`` entry point."""

from .cli import main

raise SystemExit(main())
