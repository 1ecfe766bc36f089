"""Benchmarks: render latency and training throughput, reported against the machine's matmul throughput."""
