"""kinemetric.learn."""
