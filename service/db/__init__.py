"""Database layer: models, repositories, engine factory, job queue and migration helpers.

Import the submodules directly (``service.db.models``, ``service.db.repositories``,
``service.db.engine``, ``service.db.queue``, ``service.db.migrate``); this package imports nothing
so that ``import service.db`` stays cheap.
"""
