"""``tdflow train`` and ``tdflow eval``: a GHM of your policy from your data, and its score in a tdflow world."""
