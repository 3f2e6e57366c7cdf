"""The Kinemetric retrieval service (FastAPI)."""
