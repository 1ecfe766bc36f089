"""Tests of `ssd_jax.nearest`."""
