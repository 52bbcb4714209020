"""jaxslam.sim (filled in by the foundation work)."""
