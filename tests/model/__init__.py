"""Tests of the model package: network and heads, shard dataset, metrics, the training loop."""
