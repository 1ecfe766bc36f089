"""ssd_jax: the Shape-Space Deformer and the VIRDO baseline in JAX, with a finite-element data simulator."""

__version__ = "0.1.0"
