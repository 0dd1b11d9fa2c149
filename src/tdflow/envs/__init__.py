"""tdflow.envs."""
