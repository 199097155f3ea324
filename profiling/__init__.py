"""Memory profiling of real GHVAE training steps (`ghvae memory`).

`profiling.tracker.StorageTracker` counts live tensor-storage bytes op by op (real or fake tensors);
`profiling.step.profile_step` runs `ghvae.train.stage_step` under it, estimated (FakeTensorMode) or on
real tensors; `profiling.measure` measures the same step independently, in a fresh process (peak RSS on
CPU via `ghvae.memory`, the CUDA allocator on GPU); `profiling.report` builds the paper's end-to-end vs
greedy table; `profiling.sources` reads run directories (plans are translated by the orchestrator, in
`ghvae_cli`). `ghvae/` never imports this package.
"""
