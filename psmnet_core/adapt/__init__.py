"""Label-free adaptation of PSMNet to a user's building (``psmnet-adapt``, docs/adapt.md).

``data`` reads the unlabeled pairs, ``losses`` holds the label-free losses, ``loop`` runs the fine-tuning
with exact resume, ``pictures`` draws the before/after picture and ``cli`` is the command.
"""
from .data import AdaptInputError, UnlabeledPair, UnlabeledSet, read_input
from .loop import AdaptOptions, AdaptPaths, AdaptResult, AreaDriftError, adapt

__all__ = ["AdaptInputError", "AdaptOptions", "AdaptPaths", "AdaptResult", "AreaDriftError", "UnlabeledPair",
           "UnlabeledSet", "adapt", "read_input"]
