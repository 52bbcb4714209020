"""jaxslam.metrics (filled in by the foundation work)."""
