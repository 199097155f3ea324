# The paper's scale: 64x64 frames, about 600 M parameters at K = 6 (635 M built, 574 M as stage 6 holds them: six
# encoders and decoders of 93-96 M each, plus the top module's 12 M latent head), modules of roughly
# equal parameter count. method.md: with channels doubling per module the top module would hold ~75% of
# the parameters and greedy training would save little memory. Equal width, few wide residual blocks
# (module 1 has one more, for the 3-channel convolutions it lacks); `ghvae memory --preset paper`
# reproduces the paper's end-to-end vs greedy memory table with it (docs/memory.md).
kind: ghvae
resolution: 64
action_dim: 4
groups: 32
modules:
  - {channels: 768, blocks: 4, latent_channels: 64, prior_channels: 256}
  - {channels: 768, blocks: 3, latent_channels: 64, prior_channels: 256}
  - {channels: 768, blocks: 3, latent_channels: 64, prior_channels: 256}
  - {channels: 768, blocks: 3, latent_channels: 64, prior_channels: 256}
  - {channels: 768, blocks: 3, latent_channels: 64, prior_channels: 256}
  - {channels: 768, blocks: 3, latent_channels: 64, prior_channels: 256}
