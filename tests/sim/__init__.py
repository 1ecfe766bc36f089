"""Tests of `ssd_jax.sim`."""
