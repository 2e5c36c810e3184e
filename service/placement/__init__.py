"""Where a ``shepherd`` child process (a job, a grid cell) runs: on this machine, or on
a node of a Ray cluster that Ray picks. See README.md."""
