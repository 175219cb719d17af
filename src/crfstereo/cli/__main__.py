"""``python -m crfstereo.cli`` (and ``torchrun -m crfstereo.cli``): the ``crfstereo`` command."""

from crfstereo.cli import main

raise SystemExit(main())
