"""Function approximators: normalised RBF network, LLR memory, LSTD(lambda)."""
