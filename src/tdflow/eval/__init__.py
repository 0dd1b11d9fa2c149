"""tdflow.eval."""
