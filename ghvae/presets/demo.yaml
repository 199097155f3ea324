# 64x64 frames; a stage trains usefully on 2 CPU cores in minutes.
kind: ghvae
resolution: 64
action_dim: 4
groups: 8
modules:
  - {channels: 32, blocks: 1, latent_channels: 8, prior_channels: 32}
  - {channels: 64, blocks: 1, latent_channels: 16, prior_channels: 64}
  - {channels: 128, blocks: 1, latent_channels: 32, prior_channels: 96}
  - {channels: 192, blocks: 1, latent_channels: 32, prior_channels: 128}
