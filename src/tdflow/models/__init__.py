"""tdflow.models."""
