"""The REST API: jobs, their metrics, events and plots; workers; health (see README.md)."""

from service.rest.app import create_app
from service.rest.server import serve

__all__ = ["create_app", "serve"]
