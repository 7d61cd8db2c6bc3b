"""Robustness campaigns: the paper's guarantee over an uncertainty set of true plants and initial
errors, on Dask, resumable. ``spec``: the spec and the sample set; ``worker``: what a
Dask worker runs; ``engine``: the cluster and the progress bar; ``store``: OUT on disk;
``worst``: the worst-case search; ``report``: figures and report.md; ``run``: the orchestration;
``command``: the ``campaign`` subcommand."""
