"""The video tokenizer: a causal 3D-convolution VAE with the Wan2.1 VAE's interface."""
