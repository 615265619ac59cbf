"""The ``madg`` command line, built from settings dataclasses with tyro."""
