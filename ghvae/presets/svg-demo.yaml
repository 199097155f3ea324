# The SVG'-style baseline (Villegas et al. 2019) at 64x64: one conv VAE level to 8x8 maps, ConvLSTM
# prior, posterior and frame predictor. M = conv_multiplier, K = lstm_multiplier are their width knobs.
kind: svg
resolution: 64
action_dim: 4
groups: 8
svg: {base_channels: 32, conv_multiplier: 1, lstm_channels: 64, lstm_multiplier: 1, latent_channels: 8, downsamples: 3}
