"""Use cases of the HTTP API: one module per resource, each a set of plain functions.

Routes parse and validate the request, call one use case, and shape the answer; a use case does
its reads and writes inside one transaction and raises :mod:`service.api.errors` for the client.
"""
