# 64x64 frames; a stage trains usefully on 2 CPU cores in minutes. The priors of the lower modules
# (ConvLSTMs at 32x32 and 16x16) dominate a stage's cost, so they are kept narrow.
# Three deviations from the paper, each measured (docs/model.md, "Training recipe"): the bottom decoder warps
# and composites x_t at full resolution (output: warp; the paper re-synthesises every pixel), actions
# also enter every decoder (decoder_actions, the general form of appendix C), and beta = 1e-5 for
# latents of 4x32x32 values. The paper's settings: overrides {output: direct, decoder_actions: false,
# beta: 1.0e-4}.
kind: ghvae
resolution: 64
action_dim: 4
groups: 8
output: warp
decoder_actions: true
beta: 1.0e-5
modules:
  - {channels: 32, blocks: 1, latent_channels: 4, prior_channels: 16}
  - {channels: 64, blocks: 1, latent_channels: 8, prior_channels: 32}
  - {channels: 128, blocks: 1, latent_channels: 16, prior_channels: 64}
  - {channels: 192, blocks: 1, latent_channels: 32, prior_channels: 96}
