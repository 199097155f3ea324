# The main job: what `make demo` runs on a fresh machine (9 minutes on 2 CPU cores, measured).
# Collect tabletop-push exploration data and goal tasks -> greedy stages K = 1..3 (each its own process,
# stages 2 and 3 on the frozen encoders' feature cache) -> end-to-end fine-tuning -> video metrics of
# every stage -> planning with the model, the simulator oracle and random actions -> runs/<id>/report.md.
name: demo
seed: 0
dataset:
  root: runs/data/tabletop-push-explore
  collect: {env: tabletop-push, episodes: 120, steps: 20, workers: 1, seed: 0, policy: explore}
  resolution: 64
  context: 2
  horizon: 10
model:
  preset: demo
  modules: 3
stages:
  steps: 150
  batch_size: 4
  lr: 0.002
  checkpoint_every: 50
  log_every: 10
  feature_cache: true
  cache_dtype: float16
finetune:
  steps: 50
  lr: 0.0003
evaluations:
  - {kind: video, samples: 3, windows: 16, per_stage: true}
  - kind: plan
    env: tabletop-push
    tasks: runs/data/tabletop-push-goals
    collect_tasks: {env: tabletop-push, episodes: 20, steps: 12, seed: 1000, policy: goal}
    trials: 2
    max_steps: 20        # the paper runs 50; on 2 CPU cores a re-plan (140 x 10 predictions) takes ~10 s
    references: [oracle, random]
resources:
  backend: local
  cpus_per_job: 1
  max_parallel: 2
  retries: 1
