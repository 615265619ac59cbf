"""Data sets: scenarios, generation from the ECE solver, file format, import/export.

* :mod:`madg.data.dataset`: the in-memory :class:`Dataset`;
* :mod:`madg.data.scenarios`: ``crossing``, ``maxent-madg`` and ``circle``;
* :mod:`madg.data.generate`: :func:`generate` from :class:`GenerateSettings`, shards
  and :func:`merge`;
* :mod:`madg.data.io`: the HDF5 file (:func:`save`, :func:`load`);
* :mod:`madg.data.convert`: the prior work's ``demo_data`` layout and ``.npz`` arrays;
* :mod:`madg.data.stats`: quality statistics.
"""

from madg.data.dataset import SPLIT_NAMES, TEST, TRAIN, VAL, Dataset
from madg.data.generate import GenerateSettings, generate
from madg.data.io import load, save
from madg.data.merge import merge

__all__ = [
    "SPLIT_NAMES",
    "TEST",
    "TRAIN",
    "VAL",
    "Dataset",
    "GenerateSettings",
    "generate",
    "load",
    "merge",
    "save",
]
