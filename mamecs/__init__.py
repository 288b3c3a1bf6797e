"""MAMECS: multi-head attention multi-robot exploration in continuous space."""

__version__ = "0.1.0"
