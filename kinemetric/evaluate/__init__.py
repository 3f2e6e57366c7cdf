"""kinemetric.evaluate."""
