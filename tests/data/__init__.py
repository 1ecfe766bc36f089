"""Tests of `ssd_jax.data`."""
