"""The numba options of every compiled function of the project (the planners' kernels, the graph helpers, the
junction gate's search): compiled on first use and cached on disk, no fast-math (the kernels give the numbers of
the numpy code they replaced, to the bit)."""

JIT = {"cache": True, "nogil": True, "fastmath": False}
