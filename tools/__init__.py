"""Command-line tools beside the pipeline: experiment studies, the learning study, prediction on
one photo, fingerprints of a run. Each is run as `python -m tools.<name>`."""
