"""Speed measurements: the train step against a PyTorch twin."""
