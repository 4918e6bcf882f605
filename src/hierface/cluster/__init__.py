"""Running the build on more than one core or machine.

* :mod:`~hierface.cluster.budget`: the BLAS/OpenMP thread budget of a command's worker threads.
* :mod:`~hierface.cluster.tree`: the fixed merge tree over chunk results (the same tree however
  tasks are scheduled, so results are reproducible).
* :mod:`~hierface.cluster.dask_run`: Dask glue (client start-up, submitting path-in / path-out tasks).

The maths stays in :mod:`hierface.models`; this package only decides where and in which order it runs.
"""
