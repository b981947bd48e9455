"""Cloud aggregator tier: weighting strategies, server step and round checkpoints."""
