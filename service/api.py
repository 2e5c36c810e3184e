"""The REST API's former module: it lives in ``service/rest/`` now (see its README.md).
These names stay importable from here until their importers use ``service.rest``."""

from service.rest import create_app, serve
from service.rest.admission import guide_module_allowed

__all__ = ["create_app", "guide_module_allowed", "serve"]
