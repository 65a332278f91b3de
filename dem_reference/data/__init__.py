"""Package data of ``dem_reference`` (a package so that setuptools ships its files)."""
