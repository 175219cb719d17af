"""``python -m crfstereo``: the ``crfstereo`` command."""

from crfstereo.cli import main

raise SystemExit(main())
