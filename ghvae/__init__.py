"""ghvae."""
