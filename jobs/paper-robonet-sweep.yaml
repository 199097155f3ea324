# Ablation 1 at the paper's scale: greedy K = 2, 4, 6 as one sweep. The members share their first two
# stages (same job keys), so stages 1-2 run once and stages 3-4 once for K = 4 and 6.
name: paper-robonet-sweep
seed: 0
dataset:
  root: /data/robonet-lerobot
  resolution: 64
  context: 2
  horizon: 10
model: {preset: paper, modules: 6}
stages: {steps: 200000, batch_size: 8, lr: 0.0003, checkpoint_every: 2000, log_every: 100, cache_dtype: bfloat16}
evaluations:
  - {kind: video, samples: 5, windows: 256}
resources: {backend: ray, processes_per_stage: 4, gpus_per_stage: 4, cpus_per_job: 4, retries: 3, device: cuda}
sweep:
  grid: {model.modules: [2, 4, 6]}
