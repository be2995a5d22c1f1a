"""The Hydra configs of the console scripts (package data; ``eaip_torch.cli.CONFIG_DIR``)."""
