# The paper's ablations on our data (docs/ablations.md): one sweep on the demo's data (its members share
# jobs through job keys: the greedy members' stage 1, the data; the demo's own stages are longer).
# Every member trains 900 steps of batch 4 before any fine-tuning:
#   greedy:   greedy K = 1..3 (500 + 2 x 200 steps; Ablation 1, every stage scored), then 200 steps of
#             end-to-end fine-tuning on the model's own rollouts (Ablation 2)
#   e2e:      all three modules end to end from scratch for 900 steps (against greedy K = 3)
#   uniform:  greedy K = 1..3 with a N(0, I) prior instead of the learned one (Ablation 4)
#   one:      K = 1 for all 900 steps: "better with K" at matched total steps, not only more steps
#   svg:      the SVG'-style baseline, end to end, 900 steps (its step peak beside the greedy stages')
#   paper:    K = 1 for 900 steps with the paper's settings (output: direct, actions in the prior only,
#             beta 1e-4): what the demo preset's deviations are measured against
# Video metrics only (every stage, beside copy-last-frame): planning is judged by jobs/tabletop.yaml.
# The tables, findings and wall-clock time are in docs/ablations.md.
name: ablations
seed: 0
dataset:
  root: runs/data/tabletop-push-explore
  collect: {env: tabletop-push, episodes: 120, steps: 20, workers: 2, seed: 0, policy: explore}
  resolution: 64
  context: 2
  horizon: 10
model:
  preset: demo
  modules: 3
stages:
  steps: 200
  batch_size: 4
  lr: 0.001
  checkpoint_every: 100
  log_every: 10
  feature_cache: true
  cache_dtype: float16
  per_module: {1: {steps: 500}}
finetune:
  steps: 200
  batch_size: 4
  lr: 0.0003
  lr_schedule: cosine
  rollout: true
evaluations:
  - {kind: video, samples: 3, windows: 32, per_stage: true}
resources:
  backend: local
  cpus_per_job: 2        # max_parallel at its default, cores / cpus_per_job: one job at a time on 2 cores
  retries: 1
sweep:
  members:
    - {}
    - {stages.mode: end-to-end, stages.steps: 900, stages.per_module: {}, finetune: null}
    - {model.prior: uniform, finetune: null}
    - {model.modules: 1, stages.per_module: {1: {steps: 900}}, finetune: null}
    - {model.preset: svg-demo, model.modules: 1, stages.mode: end-to-end, stages.steps: 900, stages.per_module: {}, finetune: null}
    - {model.modules: 1, model.overrides: {output: direct, decoder_actions: false, beta: 1.0e-4}, stages.per_module: {1: {steps: 900}}, finetune: null}
