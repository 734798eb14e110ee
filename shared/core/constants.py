"""The paper's constants of the field, in one place that imports nothing heavy (the command line reads them for
its defaults without loading torch)."""

DEFAULT_MU_M = 0.02  # truncation μ of the signed distance, metres (paper §4.1)
DEFAULT_DELTA = 1e-6  # δ in the weighted means' denominators, so a point no view sees gets 0, not NaN
