"""The benchmarks, run as `python -m bench.<name>` from the project root: each prints its figures
and writes them as JSON to reports/bench/<name>.json (geometry_oracle: to its --out)."""
