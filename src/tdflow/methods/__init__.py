"""tdflow.methods."""
