"""The visuomotor model package: vocabulary, dataset loader, network, training.

Kept light on purpose: importing `model` pulls in nothing heavy (no torch); import the
submodules (model.vocab, model.data, ...) you need.
"""
