"""Data sets: scenarios, generation from the ECE solver, file format, import/export."""

from madg.data.dataset import SPLIT_NAMES, TEST, TRAIN, VAL, Dataset

__all__ = ["SPLIT_NAMES", "TEST", "TRAIN", "VAL", "Dataset"]
