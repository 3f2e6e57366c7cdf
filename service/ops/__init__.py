"""Operator commands on the storage core: backup, restore and blob collection.

They import :mod:`service.core` only, never the HTTP API or the worker.
"""
