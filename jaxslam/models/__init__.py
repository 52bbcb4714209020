"""jaxslam.models (filled in by the foundation work)."""
