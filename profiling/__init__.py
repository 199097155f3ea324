"""Memory profiling of real GHVAE training steps (`ghvae memory`).

`profiling.tracker.StorageTracker` counts live tensor-storage bytes op by op (real or fake tensors);
`profiling.step.profile_step` runs `ghvae.train.stage_step` under it, estimated (FakeTensorMode) or
measured; `profiling.report` builds the paper's end-to-end vs greedy table; `profiling.sources` reads
plans and run directories. `ghvae/` never imports this package.
"""
