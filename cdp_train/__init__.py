"""cdp_train — the ContactDP multimodal diffusion policy and its training."""
