"""Tests of the VIRDO baseline (``ssd_jax.virdo``) and its probe."""
