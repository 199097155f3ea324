# For tests: 32x32 frames, trains in seconds on a CPU.
kind: ghvae
resolution: 32
action_dim: 4
groups: 4
modules:
  - {channels: 8, blocks: 1, latent_channels: 4, prior_channels: 8}
  - {channels: 16, blocks: 1, latent_channels: 4, prior_channels: 16}
  - {channels: 32, blocks: 1, latent_channels: 8, prior_channels: 16}
  - {channels: 32, blocks: 1, latent_channels: 8, prior_channels: 16}
