"""The `ghvae` command line: the one place that ties the library, the orchestrator and the profiler together."""
