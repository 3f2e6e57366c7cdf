"""kinemetric.features."""
