"""Descriptor database: the HDF5 descriptor file, the FAISS index, retrieval and metrics.

Nothing here imports torch.
"""


class DBError(Exception):
    """A user-facing database error: the message names the file and the problem."""
