"""The libraries that make the data set, one subpackage or module per stage that uses it:
`etr` (treebank format, generator, command language, samples), `backgrounds` (the photos), `calibration`
(calibrate), `render` (render), `ik` (ik), `shards` (shards)."""
