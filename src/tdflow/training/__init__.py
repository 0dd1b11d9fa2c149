"""tdflow.training: the shared Trainer, checkpoints and logging (named so that `tdflow.train` stays the training function)."""
