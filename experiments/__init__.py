"""One command per table of the SSD paper, over the ``ssd_jax`` library.

    python -m experiments.shape_recon                  # Table I (split known)
    python -m experiments.force_gen --split highest    # Table II, one column per split
    python -m experiments.object_gen --k 0             # Table III (k = 0: No deformed)
    python -m experiments.efficiency                   # Table IV
    python -m experiments.report                       # results/REPORT.md

``common`` is the shared harness (options, fit → reconstruct → evaluate →
write), ``tables`` and ``figures`` the paper-layout tables and the figures,
``paper_numbers`` the published numbers.
"""
