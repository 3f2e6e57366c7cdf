"""Database layer: models, repositories, engine factory, job queue and migration helpers.

Import the submodules directly (``service.core.db.models``, ``service.core.db.repositories``,
``service.core.db.engine``, ``service.core.db.queue``, ``service.core.db.migrate``); this package
imports nothing so that ``import service.core.db`` stays cheap.
"""
