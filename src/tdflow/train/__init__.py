"""tdflow.train."""
