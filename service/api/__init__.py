"""The HTTP API: the FastAPI app, its routes, schemas, dependencies and use cases.

Built on :mod:`service.core`; it imports the worker only where ``create_app`` starts the
embedded worker (``service.api.app -> worker.loop``, the one declared exception).
"""
