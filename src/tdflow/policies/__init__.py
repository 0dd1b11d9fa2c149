"""tdflow.policies."""
