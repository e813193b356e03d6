import models.numba_cache  # noqa: F401  (first: keys numba's cache on the sources before any kernel is compiled)
