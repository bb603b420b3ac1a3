"""The ETR block world: the treebank format and its reader, the built-in generator, the command
language and the canonical sample list (stage `etr`)."""
