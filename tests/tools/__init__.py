"""Tests of the command-line tools: experiment studies, prediction, benchmarks."""
