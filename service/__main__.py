"""``python -m service`` runs the ``ocptune`` command line."""

from service.cli import main

raise SystemExit(main())
