"""``python -m ocptune.service`` runs the ``ocptune`` command line."""

from ocptune.service._entry import main

raise SystemExit(main())
