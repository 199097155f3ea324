# The main job: what `make demo` runs on a fresh machine (minutes on 2 CPU cores; docs/demo.md has the
# measured time). Collect tabletop-push exploration data and goal tasks -> greedy stages K = 1, 2 (each
# its own process, stage 2 on the frozen encoder's feature cache, teacher-forced as in the paper)
# -> end-to-end fine-tuning on the model's own rollouts -> video metrics of every stage beside
# copy-last-frame -> planning with the model, the simulator oracle and random actions -> report.
name: demo
seed: 0
dataset:
  root: runs/data/tabletop-push-explore
  collect: {env: tabletop-push, episodes: 120, steps: 20, workers: 2, seed: 0, policy: explore}
  resolution: 64
  context: 2
  horizon: 10
model:
  preset: demo
  modules: 2
stages:
  steps: 600
  batch_size: 4
  lr: 0.001
  checkpoint_every: 100
  log_every: 10
  feature_cache: true
  cache_dtype: float16
  per_module: {1: {steps: 900}}
finetune:
  steps: 200
  batch_size: 4
  lr: 0.0005             # constant, with the weight average below doing what a decaying schedule would
  rollout: true          # the model learns to continue from its own frames (not in the paper)
  ssim_weight: 0.05      # + 0.05 x (1 - SSIM) of each predicted frame (not in the paper; docs/model.md)
  ema_decay: 0.99        # the fine-tuned model is the average of its weights over ~100 steps (docs/model.md)
evaluations:
  - {kind: video, samples: 3, windows: 32, per_stage: true}
  - kind: plan
    env: tabletop-push
    tasks: runs/data/tabletop-push-goals
    collect_tasks: {env: tabletop-push, episodes: 20, steps: 12, seed: 1000, policy: goal}
    trials: 12
    sequences: 64        # the paper samples 140 a re-plan; fewer for the demo's time (docs/demo.md)
    max_steps: 20        # the paper runs 50; at 20 the references solve more (docs/evaluation.md)
    min_prefix: 3        # execute at least 3 actions a plan (the paper: 1): fewer re-plans, closer pushes
    references: [oracle, random]
resources:
  backend: local
  cpus_per_job: 2        # two threads a job: the stages and the model's planning are the critical path
  # max_parallel: the default, cores / cpus_per_job (one job at a time on 2 cores): two 2-thread jobs on
  # 2 cores slowed the critical path more than running the other job later (docs/demo.md: 10.2 -> 8.5 min of jobs)
  retries: 1
