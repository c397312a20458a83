"""manirep's simulator worker: one environment per process, driven by manirep over a pipe."""
