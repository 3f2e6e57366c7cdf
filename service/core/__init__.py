"""The storage core: settings, the database, the blob and model stores, the index.

What the worker, the API and the operator commands share. It imports neither
``service.api``, ``service.ops`` nor ``worker``, nor any web framework (import-linter
contracts in pyproject.toml).
"""
