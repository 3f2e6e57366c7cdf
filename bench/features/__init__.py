"""Feature benchmarks: ``python -m bench.features`` (speed) and ``.sketch_accuracy``."""
