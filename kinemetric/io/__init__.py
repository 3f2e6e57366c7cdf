"""kinemetric.io."""
