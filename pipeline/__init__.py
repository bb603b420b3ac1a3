"""Stages of the DVC pipeline, one module each (`python -m pipeline.<stage>`), and their helpers.

Importing the package pins the float path of the libraries that choose kernels by CPU
(core.floatpaths), before a stage module imports them."""

from core import floatpaths

floatpaths.pin()
