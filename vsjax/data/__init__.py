"""Bundled data: the virtual milky PMMA of `make_default.py` (not a measurement)."""

from importlib import resources

DEFAULT_DATASET = "pmma_virtual.nc"


def default_dataset_path() -> str:
    """Path of the bundled virtual PMMA dataset (netCDF)."""
    return str(resources.files(__package__) / DEFAULT_DATASET)
