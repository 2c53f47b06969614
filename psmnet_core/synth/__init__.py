"""Synthetic stereo-panorama scenes: the project's training data.

    from psmnet_core.synth import SynthConfig, make_pair
    pair = make_pair(seed=7, width=512)

:func:`sample_pair_geometry` gives the ground truth of a pair without rendering.
"""
from .config import SynthConfig
from .pair import SynthPair, make_pair, render_geometry
from .scene import PairGeometry, sample_pair_geometry, stratum_of

__all__ = ["SynthConfig", "SynthPair", "make_pair", "sample_pair_geometry", "PairGeometry", "render_geometry",
           "stratum_of"]
