"""Perception backends (features, instance masks, mask tracking) and multi-view mask consensus.

Backends sit behind small interfaces with registries keyed by the config's `type`; model libraries
(transformers) are imported lazily inside the backends that need them.
"""
