"""Tests of the evaluate stage and its report, on fixture shards and a tiny trained model."""
