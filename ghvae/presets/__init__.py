"""Model presets as YAML data (see ghvae.config.load_model_config)."""
