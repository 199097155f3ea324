# The paper's scale: 64x64 frames, about 600 M parameters at K = 6, modules of roughly equal parameter
# count (method.md: with channels doubling per module the top module would hold ~75% of the parameters
# and greedy training would save little memory). Lower modules are narrower but deeper.
kind: ghvae
resolution: 64
action_dim: 4
groups: 32
modules:
  - {channels: 256, blocks: 32, latent_channels: 64, prior_channels: 256}
  - {channels: 320, blocks: 20, latent_channels: 64, prior_channels: 320}
  - {channels: 384, blocks: 14, latent_channels: 64, prior_channels: 384}
  - {channels: 448, blocks: 10, latent_channels: 64, prior_channels: 448}
  - {channels: 512, blocks: 7, latent_channels: 64, prior_channels: 512}
  - {channels: 576, blocks: 5, latent_channels: 64, prior_channels: 576}
