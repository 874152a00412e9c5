"""Shared test set-up: headless matplotlib with its cache in the temp folder."""

import os
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("MPLCONFIGDIR", os.path.join(tempfile.gettempdir(), "piezo_opt_mpl"))
