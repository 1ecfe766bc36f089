"""ssd_jax: the Shape-Space Deformer and the VIRDO baseline in JAX, with a finite-element data simulator.

Importing the package sets glibc's malloc to keep XLA:CPU's freed buffers
(``ssd_jax.host_memory``; ``SSD_JAX_HOST_ALLOCATOR=system`` opts out).
"""

from ssd_jax import host_memory

__version__ = "0.1.0"

host_memory.retain_freed_buffers()
