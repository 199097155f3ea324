# 64x64 frames; a stage trains usefully on 2 CPU cores in minutes. The priors of the lower modules
# (ConvLSTMs at 32x32 and 16x16) dominate a stage's cost, so they are kept narrow.
kind: ghvae
resolution: 64
action_dim: 4
groups: 8
modules:
  - {channels: 32, blocks: 1, latent_channels: 4, prior_channels: 16}
  - {channels: 64, blocks: 1, latent_channels: 8, prior_channels: 32}
  - {channels: 128, blocks: 1, latent_channels: 16, prior_channels: 64}
  - {channels: 192, blocks: 1, latent_channels: 32, prior_channels: 96}
