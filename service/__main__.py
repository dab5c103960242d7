"""``python -m ocptune.service`` runs the ``ocptune`` command line."""

from ocptune.service.cli import main

raise SystemExit(main())
