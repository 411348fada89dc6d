"""tcwm_rl: latent world models for control as interchangeable TorchRL parts."""

__version__ = "0.1.0"
