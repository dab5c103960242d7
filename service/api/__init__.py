"""ocptune's HTTP API (FastAPI): submit studies, read trials and the Pareto front.

:func:`create_app` builds the app on :class:`Settings` (``OCPTUNE_*`` environment
variables); ``ocptune serve`` runs it with uvicorn. One router per resource in
:mod:`.routers`; the storage and the bearer token are dependencies (:mod:`.deps`); errors
become JSON (:mod:`.errors`). The web process never simulates: workers do.
"""

from ocptune.service.api.app import create_app
from ocptune.service.api.settings import Settings, get_settings

__all__ = ["Settings", "create_app", "get_settings"]
