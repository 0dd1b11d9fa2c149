"""tdflow.planning."""
