"""Tests of `ssd_jax.ssd`."""
