"""The ParkDiffusion++ network: encoder, tokenizer, joint predictor, denoiser, inference."""
