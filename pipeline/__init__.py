"""Stages of the DVC pipeline, one module each (`python -m pipeline.<stage>`), and their helpers."""
