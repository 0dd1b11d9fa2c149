"""tdflow.paths."""
