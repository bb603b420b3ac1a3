"""What the `evaluate` stage and the experiment tools compute and show from a trained model:
inference over the validation shards, the metrics and the report."""
