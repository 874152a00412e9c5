"""Shared test set-up: headless matplotlib and a private compile cache."""

import os
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("MPLCONFIGDIR", os.path.join(tempfile.gettempdir(), "piezo_opt_mpl"))
