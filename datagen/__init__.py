"""The libraries that make the data set, one subpackage or module per stage that uses it:
`etr` (treebank format, generator, command language, samples), `scenery` (backgrounds), `calibration`
(calibrate), `render` (render), `robot` (ik), `shards` (shards)."""
