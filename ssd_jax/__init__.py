"""ssd_jax: the Shape-Space Deformer and the VIRDO baseline in JAX, with a finite-element data simulator.

Importing the package changes nothing in the process. The command-line entry
points (``python -m ssd_jax``, ``experiments``, ``benchmarks``) first apply
``ssd_jax.host_memory.retain_freed_buffers()``, glibc malloc settings that
keep XLA:CPU's freed buffers; a library user opts in by calling it.
"""

__version__ = "0.1.0"
