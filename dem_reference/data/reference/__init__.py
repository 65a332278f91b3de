"""The shipped reference DEM profiles (``reference_theta*.h5``); see ``dem_reference.reference``."""
