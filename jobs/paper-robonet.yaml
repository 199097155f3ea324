# The paper's RoboNet-scale configuration (section 4, appendix A.1): K = 6 modules of about 100 M
# parameters each (the `paper` preset, 574 M parameters as stage 6 holds them), batch 32 over 4 GPUs,
# two context frames and a rollout horizon of 10 at 64x64. Each greedy stage is one Ray task running
# torchrun with 4 processes (NCCL) on one 4-GPU node; stages 2..6 read the frozen encoders' features
# from the cache (bf16) instead of loading encoders 1..k-1.
#
#   ray start --head ...            # on the cluster; the runs directory must be on shared storage
#   ghvae submit jobs/paper-robonet.yaml --backend ray --address HEAD:6379 --runs-dir /shared/ghvae-runs
#
# The dataset is RoboNet in LeRobot v3 format: a local root (e.g. converted from MCAP with
# `ghvae import-mcap`, or `ghvae collect`), or a repo id already in the local Hub cache (read offline).
# `ghvae memory jobs/paper-robonet.yaml --batch 8` gives the expected peak per GPU for each stage.
name: paper-robonet
seed: 0
dataset:
  root: /data/robonet-lerobot   # change to your dataset
  image_key: null               # the only/first camera
  action_key: action
  resolution: 64
  context: 2
  horizon: 10
model:
  preset: paper
  modules: 6
stages:
  steps: 200000
  batch_size: 8                 # per process: 4 processes x 8 = the paper's batch of 32
  lr: 0.0003
  checkpoint_every: 2000
  log_every: 100
  feature_cache: true
  cache_dtype: bfloat16
finetune:
  steps: 20000
  lr: 0.00005
evaluations:
  - {kind: video, samples: 5, windows: 256, per_stage: true}
resources:
  backend: ray
  processes_per_stage: 4
  gpus_per_stage: 4
  cpus_per_job: 4
  retries: 3
  device: cuda
